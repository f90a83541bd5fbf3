"""Snapshots of the main screens (pytest-textual-snapshot). Update with `--snapshot-update`
after checking the SVGs in tests/__snapshots__/ by eye.

What varies is removed: the clock (log times are fixed, TZ is UTC), ETAs (none), the image
renderer (half-block, not the terminal's protocol), paths (a fixed folder), animation (bars
have a total, no indeterminate pulse; no cursor blink: nothing here has a text cursor).
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import pytest
from test_tui_fakecell import fake_cell, fake_result, write_png

from fitngp.cell.calibrate import StepResult
from fitngp.cell.machine import Fault, Stage, Start
from fitngp.cell.progress import LogLine, Progress
from fitngp.cell.runs import RunFolder
from fitngp.tui.app import make_app
from fitngp.tui.wizard import CalibrationWizard

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

FIXED = Path("/tmp/fitngp-tui-snapshots")  # shown on screen: must not vary between runs
T0 = 1_800_000_000.0  # 2027-01-15 08:00:00 UTC


@pytest.fixture(autouse=True)
def utc(monkeypatch):
    monkeypatch.setenv("TZ", "UTC")
    time.tzset()
    yield
    monkeypatch.undo()
    time.tzset()


@pytest.fixture
def files():
    shutil.rmtree(FIXED, ignore_errors=True)
    run = FIXED / "run-0001"
    write_png(run / "scan" / "images" / "frame_0011.png", 11)
    for j, name in enumerate(("nut_1", "washer_1")):
        write_png(run / "overlays" / f"{name}.png", 10 + j)
    (run / "poses.json").write_text("{}")
    (run / "report.md").write_text("")
    return run


def scanning_cell(tmp_path):
    cell = fake_cell(tmp_path)
    cell.connect()
    cell.machine.handle(Start(Stage.SCAN))  # the state only: nothing runs
    return cell


def publish_mid_scan(cell, run: Path):
    ch = cell.channel
    ch.publish(LogLine("connecting the arm", time=T0))
    ch.publish(LogLine(f"run folder {run}", time=T0 + 2))
    ch.publish(Progress("scan", 12, 40, metrics={"view_index": 11}, image=str(run / "scan/images/frame_0011.png")))


def test_operator_mid_scan_120x40(snap_compare, tmp_path, files):
    cell = scanning_cell(tmp_path)
    app = make_app(cell.config, cell, image_renderer="halfcell")

    async def before(pilot):
        publish_mid_scan(cell, files)
        await pilot.pause(0.1)

    assert snap_compare(app, terminal_size=(120, 40), run_before=before)
    assert app.return_code == 0  # a crash would still leave a (blank) screenshot


def test_operator_training_80x24(snap_compare, tmp_path, files):
    cell = scanning_cell(tmp_path)
    app = make_app(cell.config, cell, image_renderer="halfcell")

    async def before(pilot):
        publish_mid_scan(cell, files)
        cell.channel.publish(Progress("scan", 40, 40))
        cell.channel.publish(Progress("field", 350, 1000, metrics={"loss": 0.0123, "psnr": 27.4}))
        cell.channel.publish(LogLine("training the field on 40 views (budget 60 s, 3000 steps)", time=T0 + 60))
        await pilot.pause(0.1)

    assert snap_compare(app, terminal_size=(80, 24), run_before=before)
    assert app.return_code == 0  # a crash would still leave a (blank) screenshot


def test_operator_fault_banner(snap_compare, tmp_path, files):
    cell = scanning_cell(tmp_path)
    app = make_app(cell.config, cell, image_renderer="halfcell")

    async def before(pilot):
        publish_mid_scan(cell, files)
        cell.arm.protective = True
        cell.machine.handle(Fault("protective stop while moving to view 12",
                                  "clear the protective stop on the teach pendant, then resume", "ProtectiveStop"))
        cell.channel.publish(LogLine("FAULT during scan: ProtectiveStop: protective stop while moving to view 12",
                                     "error", time=T0 + 30))
        await pilot.pause(0.6)  # one device poll

    assert snap_compare(app, terminal_size=(100, 30), run_before=before)
    assert app.return_code == 0  # a crash would still leave a (blank) screenshot


SIZES = pytest.mark.parametrize("size", [(120, 40), (80, 24)], ids=["120x40", "80x24"])


@SIZES
def test_results_screen(snap_compare, tmp_path, files, size):
    cell = fake_cell(tmp_path)
    off = fake_result("m8x25_socket_screw_1", 2)
    off["error"] = {"translation_mm": 0.79, "rotation_deg": 8.86}
    off["spin_observable"] = False
    cell.results = [fake_result("nut_1", 0), fake_result("washer_1", 1), off]
    (files / "fit_report.json").write_text(json.dumps({"unexplained": [
        {"centre_m": [0.412, -0.031, 0.005], "best_model": "m8_nut", "best_fitness": 0.214}]}))
    cell.run = RunFolder(files)
    app = make_app(cell.config, cell, image_renderer="halfcell")

    async def before(pilot):
        app.show_results()
        await pilot.pause(0.1)

    assert snap_compare(app, terminal_size=size, run_before=before)
    assert app.return_code == 0  # a crash would still leave a (blank) screenshot


@SIZES
def test_calibration_wizard_capture_step(snap_compare, tmp_path, files, size):
    cell = fake_cell(tmp_path)
    cell.connect()
    app = make_app(cell.config, cell, image_renderer="halfcell", calibration_flow=lambda c: None)

    async def before(pilot):
        wiz = CalibrationWizard(flow=object())  # shown only: no step runs
        await app.push_screen(wiz)
        for name in ("board", "plan"):
            wiz.status[name] = "ok"
        wiz.index = 2
        wiz.status["capture"] = "ok"
        wiz.results["capture"] = StepResult(
            True, "3 of 4 views usable (1 rejected: 6 corners < 8)", ("view", "corners", "rms px", "quality"),
            [(0, 24, "0.21", "ok"), (1, 22, "0.25", "ok"), (2, 6, "—", "rejected: too few corners"),
             (3, 24, "0.19", "ok")], image=files / "scan/images/frame_0011.png")
        wiz.refresh_view()
        await pilot.pause(0.1)

    assert snap_compare(app, terminal_size=size, run_before=before)
    assert app.return_code == 0  # a crash would still leave a (blank) screenshot


@SIZES
def test_operator_idle_with_a_run_on_offer(snap_compare, tmp_path, size, monkeypatch):
    """The main screen at start: the newest unfinished run offered for r (#24 item 2)."""
    import fitngp.tui.app

    monkeypatch.setattr(fitngp.tui.app, "LogLine", lambda m, level="info": LogLine(m, level, time=T0))
    shutil.rmtree(FIXED, ignore_errors=True)
    run = RunFolder.create(FIXED, fake_cell(tmp_path).config, name="20270115-080000")
    run.mark(Stage.SCAN, "done")
    run.mark(Stage.FIELD, "interrupted")
    cell = fake_cell(FIXED)
    app = make_app(cell.config, cell, image_renderer="halfcell")

    async def before(pilot):
        await pilot.pause(0.1)

    assert snap_compare(app, terminal_size=size, run_before=before)


@SIZES
def test_help_screen(snap_compare, tmp_path, size):
    cell = fake_cell(tmp_path)
    app = make_app(cell.config, cell, image_renderer="halfcell")

    async def before(pilot):
        await pilot.press("question_mark")
        await pilot.pause(0.1)

    assert snap_compare(app, terminal_size=size, run_before=before)
