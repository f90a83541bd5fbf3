"""Messages from the cell's worker threads into the app (posted with ``post_message``: thread-safe)."""

from __future__ import annotations

from textual.message import Message


class CellUpdate(Message):
    """One item from the cell's progress channel: a Progress, a LogLine or a machine.Transition."""

    def __init__(self, item: object) -> None:
        super().__init__()
        self.item = item


class JobEnded(Message):
    """A blocking cell call (connect, run_job, resume, run_calibration) returned ``state``
    (None when it raised; ``error`` says why)."""

    def __init__(self, what: str, state: object | None, error: str = "") -> None:
        super().__init__()
        self.what = what
        self.state = state
        self.error = error
