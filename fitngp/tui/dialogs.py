"""Small modal screens: a yes/no question before abort or quit mid-job, and the wait while the
cell stops safely before the UI closes. STOP (space, escape) is the app's priority binding and
works over both."""

from __future__ import annotations

from collections.abc import Callable

from rich.text import Text
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Vertical
from textual.screen import ModalScreen
from textual.widgets import Static


class Confirm(ModalScreen[bool]):
    """``question`` with y (yes) / n (no); dismisses with the answer."""

    DEFAULT_CSS = """
    Confirm { align: center middle; }
    Confirm > Vertical { width: 72; max-width: 95%; height: auto; border: thick $warning; background: $panel;
                         padding: 1 2; }
    Confirm .keys { margin-top: 1; color: $text-muted; }
    """
    BINDINGS = [Binding("y", "answer(True)", "Yes"), Binding("n", "answer(False)", "No")]

    def __init__(self, title: str, question: str) -> None:
        super().__init__()
        self.title_text = title
        self.question = question
        self.quitting = False  # the quit dialog: ctrl+q again answers yes

    def compose(self) -> ComposeResult:
        with Vertical():
            yield Static(Text(self.title_text, style="bold"))
            yield Static(self.question, id="question")
            yield Static("y  yes      n  no      space/esc  STOP the arm", classes="keys")

    def action_answer(self, yes: bool) -> None:
        self.dismiss(yes)


class StoppingSafely(ModalScreen[None]):
    """Shown after quit mid-job: the arm is stopped; the UI closes when ``done()`` is true."""

    DEFAULT_CSS = """
    StoppingSafely { align: center middle; }
    StoppingSafely > Vertical { width: 72; max-width: 95%; height: auto; border: thick $error; background: $panel;
                                padding: 1 2; }
    """

    def __init__(self, done: Callable[[], bool], on_done: Callable[[], None], what: str = "") -> None:
        super().__init__()
        self.done = done
        self.on_done = on_done
        self.what = what

    def compose(self) -> ComposeResult:
        with Vertical():
            yield Static(Text("stopping safely, please wait", style="bold"), id="stopping-title")
            yield Static(f"The arm is stopped. Waiting for {self.what or 'the running stage'} to end at its "
                         "next safe point; the UI closes by itself when it has. The run stays resumable "
                         "(fitngp run --resume RUN_DIR).\nctrl+q again: close now.")

    def on_mount(self) -> None:
        self.set_interval(0.1, self._check)

    def _check(self) -> None:
        if self.done():
            self.on_done()
