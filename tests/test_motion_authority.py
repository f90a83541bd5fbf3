"""One motion authority: only the cell's state machine moves the arm or changes the simulated
table, and only from READY. The calibration wizard is refused during a job, at the cell and in
the UI, with the reason on screen; the arm's trajectory and the simulated world stay untouched."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest
from test_tui_fakecell import fake_cell, table_rows
from test_tui_wizard import FakeFlow

from fitngp.cell.machine import Stage, State, TransitionError
from fitngp.tui.app import make_app
from fitngp.tui.operator import OperatorScreen
from fitngp.tui.wizard import CalibrationWizard

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

VIEWS, MOVE_STEPS = 6, 25


async def wait_for(pilot, condition, timeout=30.0, what=""):
    t0 = time.monotonic()
    while not condition():
        assert time.monotonic() - t0 < timeout, f"timed out waiting for {what}"
        await pilot.pause(0.01)


async def connect_and_start(pilot, cell, until: State = State.SCANNING) -> None:
    """The operator's c then s, waiting for READY and then for ``until``."""
    await pilot.press("c")
    await wait_for(pilot, lambda: cell.state is State.READY, what="ready")
    await pilot.press("s")
    await wait_for(pilot, lambda: cell.state is until, what=until.value)


def log_text(app) -> str:
    return "\n".join(str(line) for line in app.operator.query_one("CellLog").lines)


def test_k_during_a_scan_is_refused_with_the_reason_and_the_arm_only_scans(tmp_path):
    cell = fake_cell(tmp_path / "runs", period=0.01, move_steps=MOVE_STEPS, views=VIEWS)
    flow = FakeFlow(cell, tmp_path)

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell", calibration_flow=lambda c: flow)
        async with app.run_test(size=(120, 40)) as pilot:
            await connect_and_start(pilot, cell)
            assert app.operator.check_action("calibrate", ()) is None  # shown disabled in the footer
            await pilot.press("k")
            await pilot.pause(0.05)
            assert isinstance(app.screen, OperatorScreen)  # the wizard did not open
            assert "Calibrate: the cell is scanning: calibration moves the arm" in log_text(app)
            # the reason reaches the operator as a notification too
            assert any("calibration moves the arm" in n.message for n in app._notifications)
            await wait_for(pilot, lambda: cell.state is State.DONE and table_rows(app) == len(cell.results),
                           what="the job's end and its results table")
    asyncio.run(main())
    assert flow.calls == []  # no wizard step ran
    assert cell.arm.steps == VIEWS * MOVE_STEPS  # every control period the arm moved belongs to the scan


@pytest.mark.parametrize("state_of_job", ["scanning", "reconstructing", "stopped", "paused"])
def test_a_wizard_step_is_refused_by_the_cell_outside_ready(tmp_path, state_of_job):
    cell = fake_cell(tmp_path / "runs", period=0.01, move_steps=MOVE_STEPS, views=VIEWS, field_steps=400)
    flow = FakeFlow(cell, tmp_path)
    cell.connect()
    worker = threading.Thread(target=cell.run_job)
    worker.start()
    try:
        t0 = time.monotonic()
        want = {"stopped": State.SCANNING, "paused": State.RECONSTRUCTING}.get(state_of_job, State(state_of_job))
        while cell.state is not want:
            assert time.monotonic() - t0 < 20, cell.state
            time.sleep(0.002)
        if state_of_job == "stopped":
            cell.stop()
        elif state_of_job == "paused":
            cell.pause()
            worker.join(20)
            assert cell.state is State.PAUSED
        steps = cell.arm.steps
        reason = cell.refusal("calibrate")
        assert reason is not None
        assert "calibration moves the arm" in reason or "still ending" in reason
        with pytest.raises(TransitionError):
            cell.run_wizard_step(flow, "capture", lambda r: None)
        assert flow.calls == [] and cell.arm.steps == steps
    finally:
        if cell.state in (State.SCANNING, State.RECONSTRUCTING, State.PROPOSING, State.FITTING):
            cell.abort()
        worker.join(30)
    # the stopped job's worker has ended: clearing it makes the wizard's steps possible again
    if cell.state is not State.READY:
        cell.abort()
    assert cell.refusal("calibrate") is None
    result = cell.run_wizard_step(flow, "board", lambda r: None)
    assert result.ok and cell.state is State.READY and flow.calls == ["board"]


def test_a_wizard_step_runs_as_calibrating_and_a_stop_in_it_is_cleared_not_resumed(tmp_path):
    cell = fake_cell(tmp_path / "runs", period=0.02, move_steps=50)
    flow = FakeFlow(cell, tmp_path)
    cell.connect()
    seen = []
    cell.machine.subscribe(lambda t: seen.append((t.before, t.after)))
    assert cell.run_wizard_step(flow, "board", lambda r: None).ok
    assert seen == [(State.READY, State.CALIBRATING), (State.CALIBRATING, State.READY)]
    raised: list[Exception] = []

    def capture() -> None:
        try:
            cell.run_wizard_step(flow, "capture", lambda r: None)
        except Exception as e:  # noqa: BLE001 - the stopped move's fault, raised for the wizard to show
            raised.append(e)

    worker = threading.Thread(target=capture)
    worker.start()
    t0 = time.monotonic()
    while not cell.arm.moving:
        assert time.monotonic() - t0 < 10
        time.sleep(0.002)
    cell.stop()
    worker.join(10)
    assert cell.state is State.STOPPED and raised
    # resume would re-enter calibration half-way: refused, with what to do instead
    assert "calibration wizard (a)" in cell.refusal("resume")
    with pytest.raises(TransitionError, match="repeat the step"):
        cell.resume()
    cell.abort()  # the wizard's `a`
    assert cell.state is State.READY and cell.refusal("calibrate") is None


def test_a_failed_wizard_step_leaves_the_cell_ready(tmp_path):
    cell = fake_cell(tmp_path / "runs")
    flow = FakeFlow(cell, tmp_path, fail_once="board")
    cell.connect()
    with pytest.raises(RuntimeError, match="failed once"):
        cell.run_wizard_step(flow, "board", lambda r: None)
    assert cell.state is State.READY
    assert cell.run_wizard_step(flow, "board", lambda r: None).ok


def test_r_right_after_a_stop_says_the_stage_is_still_ending(tmp_path):
    cell = fake_cell(tmp_path / "runs", period=0.01, move_steps=MOVE_STEPS, views=VIEWS, field_steps=200)
    cell.connect()
    release = threading.Event()
    original = cell.pipeline.stages[Stage.FIELD]

    def slow_to_end(ctx):  # a stage that takes a while to reach its next safe point after the stop
        ok = original(ctx)
        release.wait(10)
        return ok

    cell.pipeline.stages[Stage.FIELD] = slow_to_end
    worker = threading.Thread(target=cell.run_job)
    worker.start()
    t0 = time.monotonic()
    while cell.state is not State.RECONSTRUCTING:
        assert time.monotonic() - t0 < 20
        time.sleep(0.002)
    cell.stop()
    assert cell.state is State.STOPPED
    assert "still ending" in cell.refusal("resume")
    with pytest.raises(TransitionError, match="still running"):
        cell.resume()
    release.set()
    worker.join(10)
    assert cell.refusal("resume") is None
    assert cell.resume() is State.DONE


def test_the_wizard_opens_from_ready_and_its_disabled_keys_say_why(tmp_path):
    cell = fake_cell(tmp_path / "runs")
    flow = FakeFlow(cell, tmp_path)

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell", calibration_flow=lambda c: flow)
        async with app.run_test(size=(120, 40)) as pilot:
            await pilot.press("c")
            await wait_for(pilot, lambda: cell.state is State.READY, what="ready")
            await pilot.press("k")
            wiz = app.screen
            assert isinstance(wiz, CalibrationWizard)
            await pilot.press("n")  # the board check has not run: n says so instead of doing nothing
            assert wiz.index == 0
            assert "Next: this step has not succeeded yet" in log_text(app)
    asyncio.run(main())


def test_building_the_wizard_flow_leaves_the_simulated_world_alone(tmp_path):
    from fitngp.cell.calibrate import wizard_flow
    from fitngp.cell.cell import Cell
    from fitngp.config import load_config

    cell = Cell.from_config(load_config(), sim=True, runs_dir=tmp_path / "runs")
    try:
        scene = cell.sim_world.scene
        wizard_flow(cell)  # what opening the wizard does
        assert cell.sim_world.scene is scene
        assert not any(p.name == "charuco_board" for p in (scene.patches if scene else []))
    finally:
        cell.close()


def test_a_quality_gate_failure_shows_a_banner_with_the_gate_and_what_to_try(tmp_path):
    from fitngp.errors import QualityGateFailed
    from fitngp.tui.widgets import FaultBanner

    cell = fake_cell(tmp_path / "runs")

    def starved_fit(ctx):
        raise QualityGateFailed("quality gate fit.gate_min_objects: 0 objects fitted at 3 proposals",
                                "fit.gate_min_objects", "check the catalogue")

    cell.pipeline.stages[Stage.FIT] = starved_fit

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            await connect_and_start(pilot, cell, until=State.FAULT)
            await pilot.pause(0.1)
            banner = str(app.operator.query_one(FaultBanner).render())
            assert "fit.gate_min_objects" in banner and "check the catalogue" in banner
            assert not isinstance(app.screen, type(None)) and cell.results == []
    asyncio.run(main())


@pytest.mark.parametrize("key, said", [("s", "Start: a job starts only from READY or DONE; the cell is scanning"),
                                       ("c", "Connect: already connected: the cell is scanning"),
                                       ("r", "Resume: nothing to resume: the cell is scanning")])
def test_every_other_cell_command_during_a_scan_is_refused_with_its_reason(tmp_path, key, said):
    cell = fake_cell(tmp_path / "runs", period=0.01, move_steps=MOVE_STEPS, views=VIEWS)

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            await connect_and_start(pilot, cell)
            run_dir, steps = cell.run_dir, cell.arm.steps
            await pilot.press(key)
            await pilot.pause(0.05)
            assert said in log_text(app)
            assert cell.run_dir == run_dir  # no second job, no other run folder
            await wait_for(pilot, lambda: cell.state is State.DONE and table_rows(app) == len(cell.results),
                           what="the job's end")
            assert cell.arm.steps == VIEWS * MOVE_STEPS and steps <= cell.arm.steps
    asyncio.run(main())
