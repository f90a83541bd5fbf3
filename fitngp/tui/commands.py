"""The command palette (ctrl+p): the cell's commands by name, each asking the cell first
(:meth:`fitngp.cell.cell.Cell.refusal`) exactly as its key does."""

from __future__ import annotations

from functools import partial
from typing import TYPE_CHECKING

from textual.command import DiscoveryHit, Hit, Hits, Provider

if TYPE_CHECKING:
    from fitngp.tui.app import FitngpApp

COMMANDS: tuple[tuple[str, str, str], ...] = (
    # (name in the palette, operator action, help)
    ("STOP", "stop", "halt the arm at once (space / esc)"),
    ("Connect the cell", "connect", "connect the arm, camera and gripper (c)"),
    ("Start a job", "start", "scan → field → propose → fit in a new run folder (s)"),
    ("Pause", "pause", "pause at the next safe point (p)"),
    ("Resume", "resume", "continue after a pause, STOP or fault, or the run on offer (r)"),
    ("Abort the job", "abort", "end the job after a y/n; the run folder keeps what was done (a)"),
    ("Results", "results", "the results of the last run (v)"),
    ("Calibration wizard", "calibrate", "calibrate the camera and hand-eye; only from READY (k)"),
    ("Key help", "help", "every key, what it does and when (?)"),
)


class CellCommands(Provider):
    """The cell's commands; a command the cell refuses now says why instead of acting."""

    if TYPE_CHECKING:  # the palette's app is always the FitngpApp (its cell, note, ...)
        @property
        def app(self) -> FitngpApp: ...

    def _run(self, action: str) -> None:
        app = self.app
        if action == "stop":
            app.action_stop()
            return
        if action == "help":
            app.action_help()
            return
        operator = app.operator
        reason = operator.why_disabled(action)
        if reason:
            app.note(f"{action}: {reason}", "warning")
            app.notify(reason, title=f"{action} is not available", severity="warning", timeout=5)
            return
        getattr(operator, f"action_{action}")()

    async def discover(self) -> Hits:
        for name, action, text in COMMANDS:
            yield DiscoveryHit(name, partial(self._run, action), help=text)

    async def search(self, query: str) -> Hits:
        matcher = self.matcher(query)
        for name, action, text in COMMANDS:
            score = matcher.match(name)
            if score > 0:
                yield Hit(score, matcher.highlight(name), partial(self._run, action), help=text)
