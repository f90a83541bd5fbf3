"""Calibration that flows into the job (#24 item 3): saving a calibration records it as the cell's
current one; the next job's camera poses use it, its run folder and report name it with its age;
the operator screen shows it; a job on the nominal hand-eye says so in a banner and the report."""

from __future__ import annotations

import asyncio
import datetime as dt
import json

import numpy as np
import pytest
import yaml
from test_cell_sim import sim_cell
from test_tui_app import wait_for
from test_tui_fakecell import fake_cell

from fitngp.calibration.store import load_hand_eye
from fitngp.cell.hand_eye import HandEyeInUse, hand_eye_in_use
from fitngp.cell.machine import State
from fitngp.config import DEFAULT_CONFIG, load_config
from fitngp.dataset import load_dataset
from fitngp.tui.app import make_app
from fitngp.tui.widgets import FaultBanner

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


@pytest.fixture
def calibrated(tmp_path, capsys):
    """`fitngp calibrate --headless --sim` (8 poses) run in tmp_path, as an integrator would."""
    from fitngp.cli import main

    cfg = tmp_path / "cal.yaml"
    cfg.write_text(f"extends: {DEFAULT_CONFIG}\ncalibration:\n  poses: 8\n")
    assert main(["calibrate", "--config", str(cfg), "--headless", "--sim"]) == 0
    assert "wrote current" in capsys.readouterr().out
    return tmp_path / "runs" / "calibration" / "hand_eye.yaml"


def test_nominal_without_a_record_and_current_after_calibrating(calibrated):
    record = yaml.safe_load((calibrated.parent / "current.yaml").read_text())
    assert record["hand_eye_file"] == str(calibrated.resolve()) and record["date"]
    assert "held_out_mm" in record["residuals"]
    used = hand_eye_in_use(load_config())
    assert not used.nominal and used.path == calibrated.resolve() and used.source == "current calibration"
    assert "just now" in used.line() and str(calibrated.resolve()) in used.line()


def test_without_a_calibration_the_hand_eye_is_nominal(tmp_path):
    used = hand_eye_in_use(load_config())
    assert used.nominal and "NOMINAL" in used.line()


def test_the_next_job_uses_the_saved_calibration(tmp_path, calibrated):
    cell = sim_cell(tmp_path, "runs_job")
    cell.connect()
    assert cell.run_job() is State.DONE
    run = cell.run
    saved = load_hand_eye(calibrated).tcp_T_cam
    meta = json.loads((run.root / "run.json").read_text())
    assert meta["hand_eye"]["file"] == str(calibrated.resolve()) and not meta["hand_eye"]["nominal"]
    tf = json.loads((run.scan_dir / "transforms.json").read_text())
    assert np.allclose(np.asarray(tf["fitngp"]["tcp_T_cam"], float), saved, atol=1e-9)  # the scan's camera poses
    assert load_dataset(run.scan_dir)  # the dataset still loads
    from fitngp.cell.report import write_report

    report = write_report(run, cell.config).read_text()
    assert f"hand-eye: `{calibrated.resolve()}`" in report and "before this run" in report
    cell.close()


def test_the_operator_screen_shows_the_hand_eye_and_warns_on_nominal(tmp_path):
    cell = fake_cell(tmp_path / "runs")

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            banner = app.operator.query_one(FaultBanner)
            await wait_for(pilot, lambda: banner.has_class("warning"), what="the nominal hand-eye banner")
            assert "NOMINAL" in str(banner.render())
            devices = str(app.operator.query_one("#devices").render())
            assert "hand-eye" in devices and "NOMINAL" in devices
            await pilot.press("c")
            await wait_for(pilot, lambda: cell.state is State.READY, what="ready")
            await pilot.press("s")
            await wait_for(pilot, lambda: cell.state is State.DONE, what="done")
            assert json.loads((cell.run_dir / "run.json").read_text())["hand_eye"]["nominal"]
            from fitngp.cell.report import write_report

            assert "**hand-eye: NOMINAL**" in write_report(cell.run, cell.config).read_text()
    asyncio.run(main())


def test_the_operator_screen_shows_a_calibrated_hand_eye_and_its_age(tmp_path, calibrated):
    cell = fake_cell(tmp_path / "runs", config=load_config())

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            await wait_for(pilot, lambda: "calibrated" in str(app.operator.query_one("#devices").render()),
                           what="the hand-eye line")
            assert not app.operator.query_one(FaultBanner).has_class("warning")
    asyncio.run(main())


def test_age_in_words():
    now = dt.datetime(2026, 12, 18, 12, 0, tzinfo=dt.timezone.utc)
    he = HandEyeInUse(None, "current calibration", "2026-12-18T09:00:00+00:00")
    assert he.age(now) == "3 h old"
    assert HandEyeInUse(None, "x", "2026-12-01T12:00:00+00:00").age(now) == "17 days old"
    assert HandEyeInUse(None, "x", "").age(now) == ""
