"""The key help (``?``): every key of every screen, what it does and in which states it acts;
for the operator screen's keys also whether each acts now, and if not, why (``Cell.refusal``)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from rich.table import Table
from rich.text import Text
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import VerticalScroll
from textual.screen import ModalScreen
from textual.widgets import Static

from fitngp.tui.widgets import STOP_BINDING

if TYPE_CHECKING:
    from textual import getters

    from fitngp.tui.app import FitngpApp

KEY_HELP: tuple[tuple[str, str, str, str], ...] = (
    # (screen, key, what it does, when it acts)
    ("every screen", "space / esc", "STOP: the arm halts at once; the stage ends at its next check", "always"),
    ("every screen", "?", "this help", "always"),
    ("every screen", "ctrl+p", "command palette: the cell's commands by name (each asks the cell first)", "always"),
    ("every screen", "ctrl+q", "quit; mid-job asks y/n, stops the arm and waits for the stage to end", "always"),
    ("operator", "c", "connect the arm, camera and gripper", "idle"),
    ("operator", "s", "start a job: scan → field → propose → fit (a new run folder)", "ready, done"),
    ("operator", "p", "pause at the next safe point (PAUSING… until then)", "while a stage runs"),
    ("operator", "r", "resume after a pause, STOP or fault; or continue the run on offer",
     "paused, stopped, fault (once the stage has ended); idle/ready/done with a run on offer"),
    ("operator", "a", "abort the job after a y/n (the run folder keeps what was done)",
     "running, paused, stopped, fault"),
    ("operator", "v", "results of the last run (or the newest finished run on disk)", "always"),
    ("operator", "k", "calibration wizard (moves the arm: never during a job)", "idle, ready, done"),
    ("operator", "u", "simulated pendant: clear a protective stop", "sim arm in a protective stop"),
    ("results", "↑ / ↓", "select an object: its overlay is shown", "always"),
    ("results", "b", "back to the operator screen", "always"),
    ("wizard", "enter", "run (or repeat) this step; repeating clears the later steps", "ready"),
    ("wizard", "n / u", "next (after this step succeeded) / previous step", "no step running"),
    ("wizard", "c", "connect the cell", "idle"),
    ("wizard", "a", "after a STOP or fault in a step: clear it (back to ready)", "stopped, fault"),
    ("wizard", "x", "abandon: nothing is saved, the old calibration stays", "no step running"),
)

OPERATOR_ACTIONS = {"c": "connect", "s": "start", "p": "pause", "r": "resume", "a": "abort", "k": "calibrate"}


class HelpScreen(ModalScreen[None]):
    """The keys, what they do, in which states; ``?``, ``q``, ``b`` or enter closes it."""

    if TYPE_CHECKING:  # the screen's app is always the FitngpApp (its cell, note, ...)
        app = getters.app(FitngpApp)

    DEFAULT_CSS = """
    HelpScreen { align: center middle; }
    HelpScreen > VerticalScroll { width: 96%; height: 94%; border: thick $primary; background: $panel; padding: 0 1; }
    HelpScreen #help-title { text-style: bold; }
    """
    BINDINGS = [STOP_BINDING, Binding("question_mark,q,b,enter", "close", "Close")]

    def compose(self) -> ComposeResult:
        with VerticalScroll():
            yield Static(" keys — ? q b or enter closes this; up / down scroll ", id="help-title")
            yield Static(id="help-keys")

    def on_mount(self) -> None:
        self.query_one("#help-keys", Static).update(self.key_table())

    def key_table(self) -> Table:
        """A table that wraps its cells (80 columns keep every column)."""
        table = Table(box=None, expand=True, padding=(0, 1), show_edge=False)
        table.add_column("key", no_wrap=True, style="bold")
        table.add_column("does", ratio=3)
        table.add_column("acts when", ratio=2, style="dim")
        table.add_column("now", no_wrap=True)
        operator = self.app.operator
        shown = None
        for screen, key, does, when in KEY_HELP:
            if screen != shown:
                table.add_row(Text(screen, style="bold underline"), "", "", "")
                shown = screen
            now = Text("")
            action = OPERATOR_ACTIONS.get(key) if screen == "operator" else None
            if action is not None:
                acts = operator.why_disabled(action) is None
                now = Text("yes", style="green") if acts else Text("no", style="yellow")
            table.add_row(key, does, when, now)
        table.caption = (f"The cell is {self.app.cell.machine.state.value}. A key marked 'no' says why when pressed.")
        return table

    def action_close(self) -> None:
        self.dismiss(None)
