"""The cell's state machine: states, events and one pure ``handle(event)``.

Side effects (moving the arm, training) live outside: the :class:`~fitngp.cell.cell.Cell`
performs them and reports back with events. An event that is not allowed in the current state
raises :class:`TransitionError` before anything happens. ``Stop`` is allowed in every state; the
Cell stops the arm *before* it hands the event to the machine.

The transition table (:data:`TRANSITIONS` plus the rules in :meth:`CellMachine.next_state`) is
tested exhaustively in ``tests/test_cell_machine.py``.
"""

from __future__ import annotations

import enum
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field


class State(str, enum.Enum):
    """What the cell is doing."""

    IDLE = "idle"
    """Not connected to the devices."""
    CONNECTING = "connecting"
    """Connecting to the arm, the camera and the gripper."""
    READY = "ready"
    """Connected, nothing running; a job can start."""
    CALIBRATING = "calibrating"
    """Running the calibration flow (moves the arm)."""
    SCANNING = "scanning"
    """Moving along the scan and capturing images (moves the arm)."""
    PAUSED = "paused"
    """A stage is paused at a safe point; resume continues it."""
    RECONSTRUCTING = "reconstructing"
    """Training the radiance field and refining camera poses."""
    PROPOSING = "proposing"
    """Finding where objects are (proposals) from the field."""
    FITTING = "fitting"
    """Fitting object models; writing results and the report."""
    RESCANNING = "rescanning"
    """Looking again where the fit is unsure: next best views, capture, local field update, refit
    (moves the arm; does nothing when ``rescan.rounds`` is 0)."""
    DONE = "done"
    """The job finished; results are in the run folder."""
    FAULT = "fault"
    """A device fault stopped the job; everything captured is kept. Fix the cause, then resume."""
    STOPPED = "stopped"
    """The operator stopped the arm. Resume re-plans from where the arm is; abort ends the job."""


class Stage(str, enum.Enum):
    """The stages of a job, in order (calibrate is a job of its own)."""

    CONNECT = "connect"
    CALIBRATE = "calibrate"
    SCAN = "scan"
    FIELD = "field"
    PROPOSE = "propose"
    FIT = "fit"
    RESCAN = "rescan"


STAGE_STATE = {
    Stage.CONNECT: State.CONNECTING,
    Stage.CALIBRATE: State.CALIBRATING,
    Stage.SCAN: State.SCANNING,
    Stage.FIELD: State.RECONSTRUCTING,
    Stage.PROPOSE: State.PROPOSING,
    Stage.FIT: State.FITTING,
    Stage.RESCAN: State.RESCANNING,
}
STATE_STAGE = {v: k for k, v in STAGE_STATE.items()}
ACTIVE = frozenset({State.CALIBRATING, State.SCANNING, State.RECONSTRUCTING, State.PROPOSING, State.FITTING,
                    State.RESCANNING})
"""States in which a stage is running (pause, abort and fault apply)."""
# after a stage finishes, the next state
AFTER = {
    Stage.CONNECT: State.READY,
    Stage.CALIBRATE: State.READY,
    Stage.SCAN: State.RECONSTRUCTING,
    Stage.FIELD: State.PROPOSING,
    Stage.PROPOSE: State.FITTING,
    Stage.FIT: State.RESCANNING,
    Stage.RESCAN: State.DONE,
}


# ---------------------------------------------------------------------------------------------
# events (frozen dataclasses)


@dataclass(frozen=True)
class Connect:
    """Connect to the devices."""


@dataclass(frozen=True)
class Start:
    """Start a job at ``stage`` (scan for a whole run; calibrate for calibration; a later stage
    to rerun from saved data)."""

    stage: Stage = Stage.SCAN


@dataclass(frozen=True)
class Pause:
    """Pause the running stage at the next safe point."""


@dataclass(frozen=True)
class Resume:
    """Continue a paused, faulted or stopped job."""


@dataclass(frozen=True)
class Abort:
    """End the job; keep what is on disk."""


@dataclass(frozen=True)
class Stop:
    """Stop the arm now. Allowed in every state."""

    reason: str = "operator stop"


@dataclass(frozen=True)
class Fault:
    """A device or job fault: ``cause`` says what happened, ``hint`` what to do."""

    cause: str
    hint: str = ""
    kind: str = "fault"


@dataclass(frozen=True)
class StageFinished:
    """The running stage finished."""

    stage: Stage


Event = Connect | Start | Pause | Resume | Abort | Stop | Fault | StageFinished
EVENT_TYPES = (Connect, Start, Pause, Resume, Abort, Stop, Fault, StageFinished)


class TransitionError(RuntimeError):
    """An event not allowed in the current state. Nothing happened."""

    def __init__(self, state: State, event: object, reason: str = ""):
        self.state = state
        self.event = event
        self.reason = reason
        super().__init__(reason or f"{type(event).__name__} is not allowed while the cell is {state.value}")


@dataclass(frozen=True)
class Transition:
    """One recorded transition."""

    before: State
    event: object
    after: State
    time: float


@dataclass
class CellMachine:
    """The cell's state and its transition rules. Thread-safe; listeners are called after each
    transition (outside the lock), e.g. the progress channel and the UI."""

    state: State = State.IDLE
    resume_to: State | None = None
    """The state a Resume returns to (from paused, fault or stopped)."""
    last_fault: Fault | None = None
    history: list[Transition] = field(default_factory=list)
    _lock: threading.RLock = field(default_factory=threading.RLock, repr=False)
    _listeners: list[Callable[[Transition], None]] = field(default_factory=list, repr=False)

    def subscribe(self, fn: Callable[[Transition], None]) -> None:
        self._listeners.append(fn)

    def next_state(self, event: object) -> State:
        """The state ``event`` leads to from the current one; raises TransitionError if not allowed."""
        s = self.state
        match event:
            case Stop():
                return State.STOPPED if s not in (State.IDLE, State.STOPPED) else s
            case Connect() if s is State.IDLE:
                return State.CONNECTING
            case Start(stage=stage) if s in (State.READY, State.DONE) and stage is not Stage.CONNECT:
                return STAGE_STATE[stage]
            case Pause() if s in ACTIVE:
                return State.PAUSED
            case Resume() if s in (State.PAUSED, State.FAULT, State.STOPPED) and self.resume_to is not None:
                return self.resume_to
            case Abort() if s in ACTIVE or s in (State.PAUSED, State.FAULT, State.STOPPED, State.CONNECTING):
                connecting = s is State.CONNECTING or self.resume_to is State.CONNECTING
                return State.IDLE if connecting else State.READY
            case Fault() if s in ACTIVE or s in (State.CONNECTING, State.PAUSED, State.READY):
                return State.FAULT
            case StageFinished(stage=stage) if STAGE_STATE.get(stage) is s:
                return AFTER[stage]
        raise TransitionError(s, event)

    def handle(self, event: object) -> State:
        """Apply ``event``; returns the new state. Raises TransitionError (nothing changes)."""
        if not isinstance(event, EVENT_TYPES):
            raise TypeError(f"not a cell event: {event!r}")
        with self._lock:
            before = self.state
            after = self.next_state(event)
            if after in (State.PAUSED, State.FAULT, State.STOPPED) and before not in (
                    State.PAUSED, State.FAULT, State.STOPPED):
                self.resume_to = before if before in ACTIVE or before is State.CONNECTING else None
            elif after not in (State.PAUSED, State.FAULT, State.STOPPED):
                self.resume_to = None
            if isinstance(event, Fault):
                self.last_fault = event
            elif after not in (State.FAULT, State.STOPPED, State.PAUSED):
                self.last_fault = None
            self.state = after
            t = Transition(before, event, after, time.time())
            self.history.append(t)
        for fn in list(self._listeners):
            fn(t)
        return after

    def allowed(self, event: object) -> bool:
        try:
            self.next_state(event)
            return True
        except TransitionError:
            return False
