"""The state machine's transition table, exhaustively: every (state, event) pair is either
allowed with its documented next state or rejected with a typed error that changes nothing."""

import itertools

import pytest

from fitngp.cell.machine import (
    ACTIVE,
    Abort,
    CellMachine,
    Connect,
    Fault,
    Pause,
    Resume,
    Stage,
    StageFinished,
    Start,
    State,
    Stop,
    TransitionError,
)

EVENTS = [Connect(), Start(Stage.SCAN), Start(Stage.CALIBRATE), Start(Stage.FIELD), Pause(), Resume(), Abort(),
          Stop(), Fault("protective stop"), *[StageFinished(s) for s in Stage]]

# resume_to for the waiting states: a stage that was interrupted (or None)
WAITING = (State.PAUSED, State.FAULT, State.STOPPED)


def expected(state: State, resume_to: State | None, event) -> State | None:
    """The documented table; None = rejected."""
    stage_state = {Stage.CONNECT: State.CONNECTING, Stage.CALIBRATE: State.CALIBRATING, Stage.SCAN: State.SCANNING,
                   Stage.FIELD: State.RECONSTRUCTING, Stage.PROPOSE: State.PROPOSING, Stage.FIT: State.FITTING,
                   Stage.RESCAN: State.RESCANNING}
    after = {Stage.CONNECT: State.READY, Stage.CALIBRATE: State.READY, Stage.SCAN: State.RECONSTRUCTING,
             Stage.FIELD: State.PROPOSING, Stage.PROPOSE: State.FITTING, Stage.FIT: State.RESCANNING,
             Stage.RESCAN: State.DONE}
    if isinstance(event, Stop):
        return state if state in (State.IDLE, State.STOPPED) else State.STOPPED
    if isinstance(event, Connect):
        return State.CONNECTING if state is State.IDLE else None
    if isinstance(event, Start):
        return stage_state[event.stage] if state in (State.READY, State.DONE) else None
    if isinstance(event, Pause):
        return State.PAUSED if state in ACTIVE else None
    if isinstance(event, Resume):
        return resume_to if state in WAITING and resume_to is not None else None
    if isinstance(event, Abort):
        if state in ACTIVE or state in WAITING or state is State.CONNECTING:
            return State.IDLE if State.CONNECTING in (state, resume_to) else State.READY
        return None
    if isinstance(event, Fault):
        return State.FAULT if state in ACTIVE or state in (State.CONNECTING, State.PAUSED, State.READY) else None
    if isinstance(event, StageFinished):
        return after[event.stage] if stage_state[event.stage] is state else None
    raise AssertionError(event)


def machines():
    """A machine in every state (and, for the waiting states, with every resume target)."""
    for s in State:
        if s in WAITING:
            for r in [None, State.CONNECTING, *sorted(ACTIVE)]:
                if s is State.PAUSED and r not in ACTIVE:
                    continue
                yield (s, r)
        else:
            yield (s, None)


@pytest.mark.parametrize("start, event", list(itertools.product(list(machines()), EVENTS)),
                         ids=lambda x: f"{x[0].value}-{x[1].value if x[1] else None}" if isinstance(x, tuple)
                         else type(x).__name__)
def test_transition_table(start, event):
    machine = CellMachine(state=start[0], resume_to=start[1])
    before, resume_before = machine.state, machine.resume_to
    want = expected(before, resume_before, event)
    if want is None:
        with pytest.raises(TransitionError):
            machine.handle(event)
        assert machine.state is before and machine.resume_to is resume_before and not machine.history
    else:
        assert machine.handle(event) is want
        assert machine.history[-1].before is before and machine.history[-1].after is want


def test_fault_mid_scan_then_resume_returns_to_scanning():
    m = CellMachine()
    for e in (Connect(), StageFinished(Stage.CONNECT), Start(), Fault("protective stop", "clear it on the pendant")):
        m.handle(e)
    assert m.state is State.FAULT and m.resume_to is State.SCANNING
    assert m.last_fault.hint == "clear it on the pendant"
    m.handle(Resume())
    assert m.state is State.SCANNING and m.resume_to is None and m.last_fault is None


def test_stop_while_paused_keeps_the_stage_to_resume():
    m = CellMachine()
    for e in (Connect(), StageFinished(Stage.CONNECT), Start(), StageFinished(Stage.SCAN), Pause(), Stop()):
        m.handle(e)
    assert m.state is State.STOPPED and m.resume_to is State.RECONSTRUCTING


def test_whole_job_reaches_done_and_listeners_see_every_transition():
    m = CellMachine()
    seen = []
    m.subscribe(lambda t: seen.append(t.after))
    m.handle(Connect())
    m.handle(StageFinished(Stage.CONNECT))
    m.handle(Start())
    for st in (Stage.SCAN, Stage.FIELD, Stage.PROPOSE, Stage.FIT, Stage.RESCAN):
        m.handle(StageFinished(st))
    assert m.state is State.DONE
    assert seen == [State.CONNECTING, State.READY, State.SCANNING, State.RECONSTRUCTING, State.PROPOSING,
                    State.FITTING, State.RESCANNING, State.DONE]


def test_not_an_event_is_a_type_error():
    with pytest.raises(TypeError):
        CellMachine().handle("start")
