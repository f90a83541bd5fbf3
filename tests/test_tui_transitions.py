"""Visible transitions (#24 item 5): PAUSING… / STOPPING… while the stage has not reached its safe
point, r only once the stage's thread has ended, a confirmation before abort and before quitting
mid-job, and "stopping safely, please wait" until the job's thread is idle."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest
from test_tui_app import wait_for
from test_tui_fakecell import fake_cell

from fitngp.cell.machine import Stage, State
from fitngp.tui.app import make_app
from fitngp.tui.dialogs import Confirm, StoppingSafely
from fitngp.tui.results import ResultsScreen
from fitngp.tui.widgets import FaultBanner

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def gated_cell(tmp_path):
    """A fake cell whose field stage checks for a stop only once ``gate`` is set (a long step)."""
    cell = fake_cell(tmp_path)
    gate = threading.Event()
    entered = threading.Event()

    def field(ctx) -> bool:
        entered.set()
        gate.wait()
        return not ctx.should_stop()

    cell.pipeline.stages[Stage.FIELD] = field
    return cell, gate, entered


def title(app) -> str:
    return str(app.operator.query_one("#title").render())


def banner(app) -> str:
    return str(app.operator.query_one(FaultBanner).render())


async def start_to_field(pilot, cell, entered):
    await pilot.press("c")
    await wait_for(pilot, lambda: cell.state is State.READY, what="ready")
    await pilot.press("s")
    await wait_for(pilot, entered.is_set, what="the field stage")


def test_pausing_shows_until_the_safe_point(tmp_path):
    cell, gate, entered = gated_cell(tmp_path)

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            await start_to_field(pilot, cell, entered)
            await pilot.press("p")
            await wait_for(pilot, lambda: "PAUSING…" in title(app), what="PAUSING… in the title")
            assert "waiting for the field stage" in banner(app)
            assert cell.state is State.RECONSTRUCTING and cell.pending() == ("pausing", "field")
            gate.set()
            await wait_for(pilot, lambda: "PAUSED" in title(app) and "PAUSING" not in title(app), what="PAUSED")
            assert cell.state is State.PAUSED and cell.pending() is None
    asyncio.run(main())


def test_stopping_shows_and_r_waits_for_the_worker(tmp_path):
    cell, gate, entered = gated_cell(tmp_path)

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            await start_to_field(pilot, cell, entered)
            await pilot.press("space")
            await wait_for(pilot, lambda: "STOPPING…" in title(app), what="STOPPING… in the title")
            assert cell.state is State.STOPPED and "waiting for the field stage" in banner(app)
            assert app.operator.check_action("resume", ()) is None  # r shown disabled
            assert "still ending" in app.operator.why_disabled("resume")
            gate.set()
            await wait_for(pilot, lambda: not cell.worker_running, what="the worker to end")
            await wait_for(pilot, lambda: "STOPPING" not in title(app) and "STOPPED" in title(app), what="STOPPED")
            await wait_for(pilot, lambda: app.operator.check_action("resume", ()) is True, what="r enabled")
    asyncio.run(main())


def test_abort_asks_first(tmp_path):
    cell, gate, entered = gated_cell(tmp_path)

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            await start_to_field(pilot, cell, entered)
            await pilot.press("a")
            await wait_for(pilot, lambda: isinstance(app.screen, Confirm), what="the confirmation")
            await pilot.press("n")
            await wait_for(pilot, lambda: app.screen is app.operator, what="back on the operator screen")
            assert cell.pending() is None and cell.state is State.RECONSTRUCTING
            await pilot.press("a")
            await wait_for(pilot, lambda: isinstance(app.screen, Confirm), what="the confirmation")
            await pilot.press("y")
            await wait_for(pilot, lambda: "ABORTING…" in title(app), what="ABORTING…")
            gate.set()
            await wait_for(pilot, lambda: cell.state is State.READY and not cell.worker_running, what="ready")
    asyncio.run(main())


def test_quit_mid_job_asks_then_stops_safely_and_waits(tmp_path):
    cell, gate, entered = gated_cell(tmp_path)
    exited = {}

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            await start_to_field(pilot, cell, entered)
            await pilot.press("ctrl+q")
            await wait_for(pilot, lambda: isinstance(app.screen, Confirm), what="the confirmation")
            await pilot.press("n")
            await wait_for(pilot, lambda: app.screen is app.operator, what="quit cancelled")
            assert cell.state is State.RECONSTRUCTING
            await pilot.press("ctrl+q")
            await wait_for(pilot, lambda: isinstance(app.screen, Confirm), what="the confirmation")
            await pilot.press("y")
            await wait_for(pilot, lambda: isinstance(app.screen, StoppingSafely), what="stopping safely")
            assert "stopping safely, please wait" in str(app.screen.query_one("#stopping-title").render())
            assert cell.state is State.STOPPED and cell.arm.stop_time is not None  # the arm first
            t0 = time.monotonic()
            await pilot.pause(0.3)
            assert app.is_running and cell.worker_running  # still waiting for the stage
            gate.set()
            while app.is_running and time.monotonic() - t0 < 20:
                await pilot.pause(0.05)
            exited["running"] = app.is_running
            exited["worker"] = cell.worker_running
    asyncio.run(main())
    assert exited == {"running": False, "worker": False}


def test_quit_when_idle_needs_no_confirmation(tmp_path):
    cell = fake_cell(tmp_path)

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            await pilot.press("ctrl+q")
            await wait_for(pilot, lambda: not app.is_running, what="the app to close")
    asyncio.run(main())


def test_after_done_the_stage_rows_say_done_without_leftover_text(tmp_path):
    cell = fake_cell(tmp_path)

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            await pilot.press("c")
            await wait_for(pilot, lambda: cell.state is State.READY, what="ready")
            await pilot.press("s")
            await wait_for(pilot, lambda: cell.state is State.DONE, what="done")
            # the job reaches DONE a moment before the app pushes its results screen: "b" pressed
            # in between reaches the operator screen, which has nothing to go back from
            await wait_for(pilot, lambda: isinstance(app.screen, ResultsScreen), what="the results screen")
            await pilot.press("b")
            await wait_for(pilot, lambda: app.screen is app.operator, what="the operator screen")
            details = {}

            def read():
                details.update({s: str(app.operator.query_one(f"#stage-{s} .stage-detail").render())
                                for s in ("scan", "field", "fit")})
                return all(d.startswith("done") for d in details.values())

            await wait_for(pilot, read, what="every row done")
            assert all("ETA" not in d for d in details.values()), details
            assert "view 6/6" in details["scan"]
    asyncio.run(main())


def test_the_eta_comes_right_after_the_count():
    from fitngp.cell.progress import Progress
    from fitngp.tui.widgets import progress_detail

    d = progress_detail(Progress("scan", 3, 78, "re-planned from the arm's joints around view 17", 130.0))
    assert d.startswith("view 3/78 · ETA 2:10")


def test_a_job_ending_while_the_app_closes_is_not_an_error(tmp_path):
    """Closing removes the operator screen's widgets before it unmounts the screen; a job's last message
    landing in between (as a pause reaching its safe point can) must not raise."""
    from fitngp.tui.messages import JobEnded

    cell = fake_cell(tmp_path)

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            await pilot.pause()
            await app.operator.query_one("#title").remove()
            app.on_job_ended(JobEnded("run_job", State.PAUSED))  # raised NoMatches before the guard
            app.operator.refresh_devices()
            app.operator.cell_update(object())
    asyncio.run(main())
