"""The calibration wizard in a Pilot: every step by key presses to a saved result; repeat; abandon."""

from __future__ import annotations

import asyncio
import time

import pytest
from test_tui_fakecell import fake_cell, write_png

from fitngp.cell.calibrate import StepResult
from fitngp.tui.app import make_app
from fitngp.tui.wizard import STEPS, CalibrationWizard

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


class FakeFlow:
    """Steps with the shapes a real flow reports: live detections, per-view quality, a saved file."""

    def __init__(self, cell, out_dir, fail_once: str | None = None):
        self.cell = cell
        self.out_dir = out_dir
        self.fail_once = fail_once
        self.calls: list[str] = []
        self.abandoned = False

    def run_step(self, step, update):
        self.calls.append(step)
        if step == self.fail_once:
            self.fail_once = None
            raise RuntimeError(f"{step} failed once (e.g. the board left the view)")
        if step == "board":
            img = write_png(self.out_dir / "board.png", 3)
            for n in (12, 20):
                update(StepResult(n >= 8, f"{n} corners", image=img))
            return StepResult(True, "24 of 24 corners, reprojection 0.21 px", image=img)
        if step == "plan":
            return StepResult(True, "4 poses, all within limits", ("pose", "tilt °", "distance mm"),
                              [(i, 10 * i, 300) for i in range(4)])
        if step == "capture":
            rows = []
            for i in range(4):
                self.cell.arm.move_to_view(i)
                rows.append((i, 24, f"{0.2 + 0.01 * i:.2f}", "ok"))
                update(StepResult(True, f"view {i + 1}/4", ("view", "corners", "rms px", "quality"), list(rows)))
            return StepResult(True, "4 of 4 views usable", ("view", "corners", "rms px", "quality"), rows)
        if step == "solve":
            return StepResult(True, "intrinsics rms 0.23 px; hand-eye (tsai) solved")
        if step == "report":
            return StepResult(True, "methods agree within 0.3 mm / 0.05°", ("method", "Δt mm", "ΔR °"),
                              [("tsai", 0.0, 0.0), ("park", 0.2, 0.03), ("horaud", 0.3, 0.05)])
        if step == "save":
            path = self.out_dir / "hand_eye.yaml"
            path.write_text("tcp_T_cam: []\n")
            return StepResult(True, f"saved {path}")
        raise KeyError(step)

    def abandon(self):
        self.abandoned = True


async def wait_for(pilot, condition, timeout=10.0):
    t0 = time.monotonic()
    while not condition():
        assert time.monotonic() - t0 < timeout, "timed out"
        await pilot.pause(0.02)


def test_wizard_runs_every_step_to_a_saved_result(tmp_path):
    cell = fake_cell(tmp_path / "runs")
    cell.connect()
    flow = FakeFlow(cell, tmp_path, fail_once="capture")

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell", calibration_flow=lambda c: flow)
        async with app.run_test(size=(120, 40)) as pilot:
            await pilot.press("k")
            wiz = app.screen
            assert isinstance(wiz, CalibrationWizard)
            await pilot.press("n")  # not allowed before the step ran
            assert wiz.index == 0
            for name, _ in STEPS:
                assert wiz.step == name
                await pilot.press("enter")
                await wait_for(pilot, lambda: wiz.running is None)
                if wiz.status[name] == "failed":  # the injected failure: shown, then repeated
                    assert "failed once" in wiz.errors[name]
                    await pilot.press("enter")
                    await wait_for(pilot, lambda: wiz.running is None)
                assert wiz.status[name] == "ok", (name, wiz.errors)
                await pilot.press("n")  # reviewed: next
            assert (tmp_path / "hand_eye.yaml").exists()
            assert flow.calls == ["board", "plan", "capture", "capture", "solve", "report", "save"]
            assert cell.arm.steps > 0
            # repeat an earlier step: what was built on it must be redone
            await pilot.press("u", "u")
            assert wiz.step == "solve"
            await pilot.press("enter")
            await wait_for(pilot, lambda: wiz.running is None)
            assert wiz.status["solve"] == "ok" and wiz.status["save"] == "pending"
            await pilot.press("x")
            assert app.screen is app.operator
    asyncio.run(main())


def test_wizard_can_be_abandoned_and_says_so(tmp_path):
    cell = fake_cell(tmp_path / "runs")
    cell.connect()
    flow = FakeFlow(cell, tmp_path)

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell", calibration_flow=lambda c: flow)
        async with app.run_test(size=(80, 24)) as pilot:
            await pilot.press("k", "enter")
            await wait_for(pilot, lambda: app.screen.running is None)
            await pilot.press("x")
            assert app.screen is app.operator and flow.abandoned
            assert not (tmp_path / "hand_eye.yaml").exists()
    asyncio.run(main())


def test_wizard_needs_a_connected_cell_and_a_stop_is_cleared_with_a(tmp_path):
    cell = fake_cell(tmp_path / "runs")
    flow = FakeFlow(cell, tmp_path)

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell", calibration_flow=lambda c: flow)
        async with app.run_test(size=(120, 40)) as pilot:
            await pilot.press("k")
            wiz = app.screen
            assert wiz.check_action("run_step", ()) is None  # not connected
            await pilot.press("c")  # the wizard connects too
            await wait_for(pilot, lambda: cell.state.value == "ready")
            assert wiz.check_action("connect", ()) is False and wiz.check_action("run_step", ()) is True
            await pilot.press("space")  # STOP in the wizard
            await wait_for(pilot, lambda: cell.state.value == "stopped")
            wiz = app.screen
            assert wiz.check_action("run_step", ()) is None and wiz.check_action("clear_stop", ()) is True
            await pilot.press("a")
            assert cell.state.value == "ready" and wiz.check_action("run_step", ()) is True
    asyncio.run(main())


def test_wizard_on_the_simulated_cell_saves_a_calibration(tmp_path):
    """The real flow (fitngp.cell.calibrate.wizard_flow) on Cell.from_config(sim=True)."""
    from fitngp.cell.calibrate import wizard_flow
    from fitngp.cell.cell import Cell
    from fitngp.cell.machine import State
    from fitngp.config import load_config, with_overrides

    out = tmp_path / "calibration"
    config = with_overrides(load_config(), calibration={"poses": 5, "out": str(out)})
    cell = Cell.from_config(config, sim=True, runs_dir=tmp_path / "runs")

    async def main():
        app = make_app(config, cell, image_renderer="halfcell", calibration_flow=wizard_flow)
        async with app.run_test(size=(120, 40)) as pilot:
            await pilot.press("c")
            await wait_for(pilot, lambda: cell.machine.state is State.READY, timeout=60)
            await pilot.press("k")
            wiz = app.screen
            for name, _ in STEPS:
                assert wiz.step == name
                await pilot.press("enter")
                await wait_for(pilot, lambda: wiz.running is None, timeout=120)
                assert wiz.status[name] == "ok", (name, wiz.errors, wiz.results.get(name))
                await pilot.press("n")
            assert (out / "hand_eye.yaml").is_file()
            assert "saved" in wiz.results["save"].summary
            await pilot.press("x")
            assert app.screen is app.operator
    try:
        asyncio.run(main())
    finally:
        cell.close()
