"""One progress channel for the whole cell: stages publish, the headless runner and the UI listen.

Publishing is thread-safe and never blocks: a listener that raises is dropped from the call
(logged), so a broken display never stops the arm or the training.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Progress:
    """Progress of a stage: ``k`` of ``n`` (n = 0 when unknown), with an ETA and metrics.

    ``metrics`` may hold e.g. ``loss``, ``psnr`` (field), ``view_index`` (scan), ``object`` (fit).
    ``image`` optionally carries a path of the latest captured image.
    """

    stage: str
    k: int = 0
    n: int = 0
    message: str = ""
    eta_s: float | None = None
    metrics: dict[str, Any] = field(default_factory=dict)
    image: str | None = None
    time: float = field(default_factory=time.time)

    @property
    def fraction(self) -> float:
        return min(1.0, self.k / self.n) if self.n else 0.0


@dataclass(frozen=True)
class LogLine:
    """A line for the operator's log (level: info, warning, error)."""

    message: str
    level: str = "info"
    time: float = field(default_factory=time.time)


class Channel:
    """A publish/subscribe channel of Progress, LogLine and state-transition messages."""

    def __init__(self) -> None:
        self._subs: list[Callable[[object], None]] = []
        self._lock = threading.Lock()
        self._started: dict[str, tuple[float, int]] = {}

    def subscribe(self, fn: Callable[[object], None]) -> Callable[[], None]:
        with self._lock:
            self._subs.append(fn)

        def unsubscribe() -> None:
            with self._lock:
                if fn in self._subs:
                    self._subs.remove(fn)

        return unsubscribe

    def publish(self, message: object) -> None:
        with self._lock:
            subs = list(self._subs)
        for fn in subs:
            try:
                fn(message)
            except Exception:  # a display must never break the cell
                log.exception("progress listener failed")

    def progress(self, stage: str, k: int = 0, n: int = 0, message: str = "", image: str | None = None,
                 **metrics: Any) -> None:
        """Publish progress; the ETA is estimated from the rate since the stage's first report."""
        now = time.time()
        t0, k0 = self._started.setdefault(stage, (now, k))
        eta = None
        if n and k > k0 and now > t0:
            rate = (k - k0) / (now - t0)
            eta = (n - k) / rate if rate > 0 else None
        self.publish(Progress(stage, k, n, message, eta, metrics, image))

    def log(self, message: str, level: str = "info") -> None:
        getattr(log, "warning" if level == "warning" else "error" if level == "error" else "info")(message)
        self.publish(LogLine(message, level))

    def reset_stage(self, stage: str) -> None:
        self._started.pop(stage, None)
