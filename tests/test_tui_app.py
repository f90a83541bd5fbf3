"""Pilot tests of the operator UI: key presses drive the cell; STOP always reaches the arm."""

from __future__ import annotations

import asyncio
import time

import pytest
from test_tui_fakecell import fake_cell as make_fake_cell
from test_tui_fakecell import table_rows

from fitngp.cell.machine import State
from fitngp.drivers.base import ArmStatus
from fitngp.tui.app import make_app
from fitngp.tui.results import ResultsScreen
from fitngp.tui.widgets import FaultBanner

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


async def wait_for(pilot, condition, timeout: float = 20.0, what: str = "") -> None:
    t0 = time.monotonic()
    while not condition():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what or condition}")
        await pilot.pause(0.02)


@pytest.fixture
def fake_cell(tmp_path):
    return make_fake_cell(tmp_path)


def test_full_job_by_keys_reaches_results(fake_cell):
    async def main():
        app = make_app(fake_cell.config, fake_cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            await pilot.press("c")
            await wait_for(pilot, lambda: fake_cell.machine.state is State.READY, what="ready")
            await pilot.press("s")
            await wait_for(pilot, lambda: isinstance(app.screen, ResultsScreen), what="results screen")
            assert len(fake_cell.results) == 2
            await wait_for(pilot, lambda: table_rows(app) == 2, what="the results table's 2 rows")
            assert fake_cell.machine.state is State.DONE
            await pilot.press("b")
            assert app.screen is app.operator
    asyncio.run(main())


@pytest.mark.parametrize("key", ["space", "escape"])
def test_stop_key_halts_the_arm_mid_move_within_one_period(tmp_path, key):
    cell = make_fake_cell(tmp_path, move_steps=100_000)  # one move of ~200 s: STOP must end it

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            await pilot.press("c")
            await wait_for(pilot, lambda: cell.machine.state is State.READY)
            await pilot.press("s")
            await wait_for(pilot, lambda: cell.arm.moving and cell.arm.steps > 5, what="the arm moving")
            await pilot.press(key)
            steps_at_stop = cell.arm.steps
            await wait_for(pilot, lambda: not cell.arm.moving, timeout=1.0, what="the arm at rest")
            # at most the one control period in flight when STOP arrived
            assert cell.arm.steps - steps_at_stop <= 1
            assert cell.arm.last_step_time - cell.arm.stop_time <= cell.arm.period + 0.005
            q = cell.arm.q.copy()
            await pilot.pause(0.05)
            assert (cell.arm.q == q).all() and cell.arm.status() is ArmStatus.OK
            assert cell.machine.state is State.STOPPED
            assert "STOPPED" in str(app.operator.query_one(FaultBanner).render())
    asyncio.run(main())


def test_stop_works_on_every_screen_and_state(fake_cell):
    calls = []

    async def main():
        app = make_app(fake_cell.config, fake_cell, image_renderer="halfcell")
        fake_cell.stop = lambda: calls.append(type(app.screen).__name__)
        async with app.run_test(size=(120, 40)) as pilot:
            await pilot.press("space")  # idle
            await pilot.press("v")
            await pilot.press("escape")  # results screen
            await pilot.press("b", "k")
            await pilot.press("space")  # calibration wizard
    asyncio.run(main())
    assert calls == ["OperatorScreen", "ResultsScreen", "CalibrationWizard"]


def test_fault_mid_scan_shows_banner_and_resume_completes(tmp_path):
    cell = make_fake_cell(tmp_path, views=6)
    cell.arm.protective_at_view = 3

    def views_on_disk() -> int:
        return len(list((cell.run_dir / "scan" / "images").glob("*.png")))

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            await pilot.press("c")
            await wait_for(pilot, lambda: cell.machine.state is State.READY)
            await pilot.press("s")
            await wait_for(pilot, lambda: cell.machine.state is State.FAULT, what="the fault")
            await pilot.pause(0.05)
            banner = app.operator.query_one(FaultBanner)
            text = str(banner.render())
            assert banner.has_class("fault") and "protective stop" in text and "press r to resume" in text
            assert "pendant" in text
            assert views_on_disk() == 3  # the views before the fault are kept
            # r before the operator cleared the stop on the pendant: refused, still faulted
            await pilot.press("r")
            await wait_for(pilot, lambda: not app.workers, what="the refused resume")
            await pilot.pause(0.05)
            assert cell.machine.state is State.FAULT and banner.has_class("fault")
            cell.arm.protective = False  # the operator clears it on the pendant
            await pilot.press("r")
            await wait_for(pilot, lambda: isinstance(app.screen, ResultsScreen), what="results after resume")
            assert views_on_disk() == 6
            assert not banner.has_class("fault")
    asyncio.run(main())


def test_keys_not_allowed_in_the_state_are_disabled(fake_cell):
    async def main():
        app = make_app(fake_cell.config, fake_cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            op = app.operator
            assert op.check_action("start", ()) is None and op.check_action("connect", ()) is True
            await pilot.press("s")  # not allowed while idle: nothing happens
            await pilot.pause(0.05)
            assert fake_cell.machine.state is State.IDLE
            await pilot.press("c")
            await wait_for(pilot, lambda: fake_cell.machine.state is State.READY)
            assert op.check_action("start", ()) is True and op.check_action("connect", ()) is None
    asyncio.run(main())


def test_progress_of_any_stage_shows_without_breaking_the_ui(fake_cell):
    from fitngp.cell.progress import Progress

    async def main():
        app = make_app(fake_cell.config, fake_cell, image_renderer="halfcell")
        async with app.run_test(size=(80, 24)) as pilot:
            fake_cell.channel.publish(Progress("report", 1, 1, "report.md written"))
            fake_cell.channel.publish(Progress("bake", 3, 10, "baking"))  # a stage with no row yet
            fake_cell.channel.publish(Progress("scan", 2, 5, image="/nonexistent.png"))  # unreadable image
            def shown() -> bool:  # the three messages arrive from another thread: wait for the last one's effect
                empty = app.operator.query("#latest .image-empty")
                return bool(app.operator.query("#stage-bake")) and bool(empty) and "cannot show" in str(
                    empty.first().render())

            await wait_for(pilot, shown, what="the bake stage's row and the unreadable image's note")
            assert app.operator.query_one("#stage-bake").query_one(".stage-detail").render()
            assert "cannot show" in str(app.operator.query_one("#latest .image-empty").render())
            await pilot.press("space")
            assert app.is_running
    asyncio.run(main())
