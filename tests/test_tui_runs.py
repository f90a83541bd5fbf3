"""Runs you can come back to (#24 item 2): the UI opens on ``--resume RUN_DIR`` and ``r`` finishes
it; at start it offers the newest unfinished run; ``v`` opens the newest finished run from disk."""

from __future__ import annotations

import asyncio

import pytest
from test_tui_app import wait_for
from test_tui_fakecell import fake_cell, table_rows

from fitngp.cell.machine import Stage, State
from fitngp.cell.runs import RunFolder, latest_run
from fitngp.tui.app import make_app
from fitngp.tui.results import ResultsScreen
from fitngp.tui.widgets import FaultBanner

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def faulted_run(runs_dir) -> RunFolder:
    """A run that a protective stop ended at view 3 of 6, its process gone."""
    cell = fake_cell(runs_dir, views=6)
    cell.arm.protective_at_view = 3
    cell.connect()
    assert cell.run_job() is State.FAULT
    run = cell.run
    cell.close()
    return RunFolder.open(run.root)


def test_latest_run_finds_unfinished_and_finished(tmp_path):
    assert latest_run(tmp_path, finished=False) is None
    run = faulted_run(tmp_path)
    assert latest_run(tmp_path, finished=False).root == run.root
    assert latest_run(tmp_path, finished=True) is None
    assert run.describe() == f"run {run.root.name} faulted in scan"


@pytest.mark.parametrize("how", ["resume_dir", "latest"])
def test_ui_opens_on_the_run_and_r_finishes_it(tmp_path, how):
    run = faulted_run(tmp_path)
    cell = fake_cell(tmp_path, views=6)  # a new process: a new cell, idle, nothing connected

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell",
                       resume_dir=run.root if how == "resume_dir" else None)
        async with app.run_test(size=(120, 40)) as pilot:
            banner = app.operator.query_one(FaultBanner)
            await wait_for(pilot, lambda: banner.has_class("offer"), what="the offer banner")
            text = str(banner.render())
            assert run.root.name in text and "faulted in scan" in text
            assert "r resumes it" in text
            assert cell.run_dir == run.root  # the title names that run
            await pilot.press("r")  # connects, then continues the run in its folder
            await wait_for(pilot, lambda: isinstance(app.screen, ResultsScreen), what="results after resume")
            await wait_for(pilot, lambda: table_rows(app) == 2, what="the results table")
            assert cell.state is State.DONE and cell.run_dir == run.root
            assert len(list((run.root / "scan" / "images").glob("*.png"))) == 6
            assert RunFolder.open(run.root).is_done(Stage.FIT)
            assert len(list(tmp_path.iterdir())) == 1  # no new run folder
    asyncio.run(main())


def test_s_instead_of_r_starts_a_new_run(tmp_path):
    run = faulted_run(tmp_path)
    cell = fake_cell(tmp_path, views=6)

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            banner = app.operator.query_one(FaultBanner)
            await wait_for(pilot, lambda: banner.has_class("offer"), what="the offer banner")
            await pilot.press("c")
            await wait_for(pilot, lambda: cell.state is State.READY, what="ready")
            await pilot.press("s")
            await wait_for(pilot, lambda: isinstance(app.screen, ResultsScreen), what="results")
            assert cell.run_dir != run.root and cell.resumable is None
    asyncio.run(main())


def test_v_opens_the_latest_finished_run_from_disk(tmp_path):
    first = fake_cell(tmp_path)
    first.connect()
    assert first.run_job() is State.DONE
    done_dir = first.run_dir
    first.close()
    cell = fake_cell(tmp_path)

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            assert not cell.results
            await pilot.press("v")
            await wait_for(pilot, lambda: isinstance(app.screen, ResultsScreen), what="results screen")
            await wait_for(pilot, lambda: table_rows(app) == 2, what="the 2 rows read from disk")
            assert cell.run_dir == done_dir
    asyncio.run(main())


def test_calibrate_out_reaches_the_wizard_and_default_is_under_cwd(tmp_path, monkeypatch):
    """``fitngp calibrate --out DIR`` (the UI) saves where the headless run would; without --out the
    wizard saves under the current directory's runs/calibration, never in the checkout."""
    import fitngp.tui.app
    from fitngp.cell.calibrate import wizard_flow
    from fitngp.cli import main

    seen = {}

    def fake_run_app(config, cell, **kw):
        seen["out"] = wizard_flow(cell).out
        cell.close()
        return 0

    monkeypatch.setattr(fitngp.tui.app, "run_app", fake_run_app)
    monkeypatch.chdir(tmp_path)
    assert main(["calibrate", "--sim", "--out", "elsewhere/cal"]) == 0
    assert seen["out"] == tmp_path / "elsewhere" / "cal"
    assert main(["calibrate", "--sim"]) == 0
    assert seen["out"] == tmp_path / "runs" / "calibration"


def test_run_ui_honours_resume_and_out(tmp_path, monkeypatch):
    import fitngp.tui.app
    from fitngp.cli import main

    seen = {}

    def fake_run_app(config, cell, **kw):
        seen.update(kw, runs_dir=cell.runs_dir)
        return 0

    monkeypatch.setattr(fitngp.tui.app, "run_app", fake_run_app)
    assert main(["run", "--sim", "--out", str(tmp_path / "mine")]) == 0
    assert seen["runs_dir"] == tmp_path / "mine" and seen["resume_dir"] is None
    run = faulted_run(tmp_path / "old")
    assert main(["run", "--sim", "--resume", str(run.root)]) == 0
    assert seen["resume_dir"] == run.root and seen["runs_dir"] == run.root.parent
