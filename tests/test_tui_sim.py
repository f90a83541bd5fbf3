"""The operator UI on the simulated cell: ``Cell.from_config(config, sim=True)``, key presses only.

The scan is the real one (planner, ruckig, SimArm in simulated time, SimCamera renders). Field,
proposals and fit are small stand-ins here so the module stays fast on 2 cores (the real ones
train for minutes); ``test_full_real_job_reaches_results`` runs every real stage on a tiny scan (~25 s).
"""

from __future__ import annotations

import asyncio
import json
import time

import pytest
from test_tui_fakecell import table_rows

from fitngp.cell.cell import Cell
from fitngp.cell.machine import Stage, State
from fitngp.cell.pipeline import Pipeline, StageContext
from fitngp.config import load_config, with_overrides
from fitngp.drivers.base import ArmStatus
from fitngp.tui.app import make_app
from fitngp.tui.results import ResultsScreen
from fitngp.tui.widgets import FaultBanner

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

VIEWS = 5


def tiny_config(tmp_path, **sim):
    config = load_config()
    return with_overrides(config, scan={"views": VIEWS, "min_views": 3, "settle_s": 0.0},
                          camera={"width": 96, "height": 72}, cell={"runs_dir": str(tmp_path / "runs")},
                          # a step budget (a wall-clock one starves on a busy machine); gates off: the UI's
                          # part is shown whatever the tiny field finds
                          field={"budget_s": 300.0, "max_steps": 40, "gate_min_psnr_db": 0,
                                 "gate_min_step_fraction": 0, "gate_max_occupied": 1},
                          fit={"hypotheses": 8, "iterations": 20, "gate_min_objects": 0},
                          sim=sim)


def view_at_move(tmp_path, k: int) -> int:
    """The view index (what sim.faults.*_at_view names) of the tiny scan's k-th move."""
    import numpy as np

    from fitngp.cell.scan import plan_scan

    cfg = tiny_config(tmp_path)
    return plan_scan(cfg, np.asarray(cfg.arm.home, float)).moves[k].view_index


def quick_stages(pipeline: Pipeline) -> Pipeline:
    """Real connect and scan; small stand-ins for field, propose and fit (a written poses.json)."""

    def field(ctx: StageContext) -> bool:
        for k in range(1, 4):
            ctx.progress(k, 3, step=k * 10, psnr=20.0 + k)
        return True

    def propose(ctx: StageContext) -> bool:
        ctx.progress(1, 1, "1 cluster")
        return True

    def fit(ctx: StageContext) -> bool:
        obj = {"name": "nut_1", "model": "m8_nut", "position_m": [0.45, 0.0, 0.004],
               "quaternion_xyzw": [0, 0, 0, 1], "fitness": 0.8, "margin": 0.1, "symmetry": "hex_nut"}
        ctx.run.poses_path.write_text(json.dumps({"frame": "base", "units": "m", "objects": [obj]}))
        ctx.progress(1, 1, object="nut_1")
        return True

    pipeline.stages.update({Stage.FIELD: field, Stage.PROPOSE: propose, Stage.FIT: fit})
    return pipeline


async def wait_for(pilot, condition, timeout=60.0, what=""):
    t0 = time.monotonic()
    while not condition():
        assert time.monotonic() - t0 < timeout, f"timed out waiting for {what}"
        await pilot.pause(0.02)


def scan_done(cell) -> bool:
    return cell.run is not None and cell.run.is_done(Stage.SCAN)


def test_scan_train_fit_by_keys_reaches_results(tmp_path):
    config = tiny_config(tmp_path)
    cell = Cell.from_config(config, sim=True, pipeline=quick_stages(Pipeline()))

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            await pilot.press("c")
            await wait_for(pilot, lambda: cell.state is State.READY, what="connected")
            await pilot.press("s")
            await wait_for(pilot, lambda: isinstance(app.screen, ResultsScreen), what="the results screen")
            assert scan_done(cell) and cell.state is State.DONE
            n_images = len(list((cell.run_dir / "scan").rglob("*.png")))
            assert n_images >= VIEWS
            assert app.operator.query_one("#latest").path is not None  # a captured image was shown
            assert len(cell.results) == 1
            await wait_for(pilot, lambda: table_rows(app) == 1, what="the results table's row")
    try:
        asyncio.run(main())
    finally:
        cell.close()


def test_stop_mid_move_halts_the_sim_arm_within_one_control_period(tmp_path):
    config = tiny_config(tmp_path, realtime=True)  # moves take real time: there is a "mid-move"
    cell = Cell.from_config(config, sim=True, pipeline=quick_stages(Pipeline()))
    arm, dt = cell.arm, config.sim.step_time_s

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            await pilot.press("c")
            await wait_for(pilot, lambda: cell.state is State.READY)
            await pilot.press("s")
            await wait_for(pilot, lambda: arm.status() is ArmStatus.MOVING, what="the arm moving")
            await pilot.pause(0.1)
            await pilot.press("space")
            assert arm.stop_requested_at is not None  # stop() ran in the key handler, at once
            await wait_for(pilot, lambda: arm.status() is not ArmStatus.MOVING, timeout=2, what="the arm halted")
            await wait_for(pilot, lambda: arm.halted_at is not None, timeout=2)
            assert arm.halted_at - arm.stop_requested_at <= dt + 1e-9  # at most one control period
            q = cell.arm.world.q.copy()
            await pilot.pause(0.2)
            assert (cell.arm.world.q == q).all()  # nothing moves after the stop
            await wait_for(pilot, lambda: cell.state is State.STOPPED)
            await wait_for(pilot, lambda: app.operator.query_one(FaultBanner).has_class("stopped"), timeout=2)
    try:
        asyncio.run(main())
    finally:
        cell.close()


def test_fault_mid_scan_banner_then_resume_completes_the_scan(tmp_path):
    config = tiny_config(tmp_path, faults={"protective_stop_at_view": view_at_move(tmp_path, 2)})
    cell = Cell.from_config(config, sim=True, pipeline=quick_stages(Pipeline()))

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            await pilot.press("c")
            await wait_for(pilot, lambda: cell.state is State.READY)
            await pilot.press("s")
            await wait_for(pilot, lambda: cell.state is State.FAULT, what="the protective stop")
            banner = app.operator.query_one(FaultBanner)
            await wait_for(pilot, lambda: banner.has_class("fault"), timeout=2)
            text = str(banner.render())
            assert "protective stop" in text and "pendant" in text and "press r to resume" in text
            assert not scan_done(cell)
            await pilot.press("r")  # refused: still stopped on the pendant
            await wait_for(pilot, lambda: not app.workers, timeout=10, what="the refused resume")
            assert cell.state is State.FAULT
            cell.arm.clear_protective_stop()  # the operator, on the pendant
            await pilot.press("r")
            await wait_for(pilot, lambda: isinstance(app.screen, ResultsScreen), what="results after resume")
            assert scan_done(cell)
            assert not banner.has_class("fault")
    try:
        asyncio.run(main())
    finally:
        cell.close()


@pytest.mark.slow
def test_full_real_job_reaches_results(tmp_path):
    config = tiny_config(tmp_path)
    cell = Cell.from_config(config, sim=True)

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            await pilot.press("c")
            await wait_for(pilot, lambda: cell.state is State.READY)
            await pilot.press("s")
            await wait_for(pilot, lambda: isinstance(app.screen, ResultsScreen) or cell.state is State.FAULT,
                           timeout=600, what="the results screen")
            assert cell.state is State.DONE, cell.last_error
            # the UI's part: the table shows what the run fitted (how many is the pipeline's business)
            await wait_for(pilot, lambda: table_rows(app) == len(cell.results), what="the results table's rows")
            assert (cell.run_dir / "poses.json").is_file()
    try:
        asyncio.run(main())
    finally:
        cell.close()


def test_the_sim_pendant_key_clears_a_protective_stop_for_rehearsals(tmp_path):
    config = tiny_config(tmp_path, faults={"protective_stop_at_view": view_at_move(tmp_path, 1)})
    cell = Cell.from_config(config, sim=True, pipeline=quick_stages(Pipeline()))

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            assert app.operator.check_action("sim_pendant", ()) is False  # hidden while all is well
            await pilot.press("c")
            await wait_for(pilot, lambda: cell.state is State.READY)
            await pilot.press("s")
            await wait_for(pilot, lambda: cell.state is State.FAULT)
            assert cell.arm.status() is ArmStatus.PROTECTIVE_STOP
            await pilot.press("u", "r")
            await wait_for(pilot, lambda: isinstance(app.screen, ResultsScreen), what="results")
    try:
        asyncio.run(main())
    finally:
        cell.close()
