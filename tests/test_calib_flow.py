"""The calibration flow on the simulated cell (SimArm + SimCamera + renderer): the acceptance
figures against the simulated truth, the saved files, the CLI, the wizard steps, refusals."""

from __future__ import annotations

import numpy as np
import pytest

from fitngp.calibration.detect import CalibrationError
from fitngp.calibration.intrinsics import intrinsics_error
from fitngp.calibration.store import load_hand_eye, load_intrinsics
from fitngp.cell.calibrate import CalibrationFlow, calibrate_cell
from fitngp.config import load_config, with_overrides
from fitngp.geometry import pose_error
from fitngp.sim.arm import SimArm
from fitngp.sim.camera import SimCamera
from fitngp.sim.world import SimWorld


def _sim(config):
    world = SimWorld(config.sim, config.arm, config.camera)
    arm, camera = SimArm(world), SimCamera(world)
    arm.connect()
    camera.connect()
    return world, arm, camera


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    config = load_config()  # the default simulated cell: default noise, 20 planned poses
    assert config.calibration.poses == 20
    world, arm, camera = _sim(config)
    out = tmp_path_factory.mktemp("calibration")
    try:
        outcome = calibrate_cell(config, arm, camera, out, sim_world=world)
    finally:
        camera.close()
        arm.close()
    return config, world, outcome, out


def test_tsai_within_half_a_millimetre_and_a_tenth_of_a_degree_of_the_truth(calibrated):
    _, world, outcome, _ = calibrated
    he = outcome.solution.hand_eye
    assert outcome.complete and he.method == "tsai" and he.n_poses == 20
    mm, deg = pose_error(he.tcp_T_cam, world.truth.tcp_T_cam_true)
    assert mm < 0.5 and deg < 0.1, (mm, deg)
    # the nominal hand-eye is 2 mm / 0.5° off: the calibration really did something
    assert pose_error(world.truth.tcp_T_cam_nominal, world.truth.tcp_T_cam_true)[0] > 1.9
    # every method and the reprojection refinement are reported, and none is far from the truth
    assert set(he.methods) == {"tsai", "park", "horaud", "andreff", "daniilidis", "refined"}
    assert pose_error(he.methods["refined"], world.truth.tcp_T_cam_true)[0] < 1.0
    assert "refined" in outcome.report and he.refined_rms_px < 0.5


def test_intrinsics_within_half_a_percent_of_the_truth(calibrated):
    _, world, outcome, _ = calibrated
    intr = outcome.solution.intrinsics
    assert intr.source == "calibrated"
    e = intrinsics_error(intr.intrinsics, world.intrinsics)
    assert e["fx_rel"] < 0.005 and e["fy_rel"] < 0.005
    assert e["cx_px"] < 0.005 * world.intrinsics.width and e["cy_px"] < 0.005 * world.intrinsics.height


def test_calibrated_hand_eye_reduces_the_scan_camera_pose_error(calibrated):
    _, _, outcome, _ = calibrated
    nominal, calibrated_ = outcome.scan_errors["nominal"], outcome.scan_errors["calibrated"]
    assert nominal.n == calibrated_.n >= 20
    assert calibrated_.mean_mm < 0.5 * nominal.mean_mm and calibrated_.mean_deg < 0.5 * nominal.mean_deg
    assert "scan camera poses, nominal hand-eye" in outcome.report
    assert "scan camera poses, calibrated hand-eye" in outcome.report


def test_the_saved_files_load_back(calibrated):
    _, _, outcome, out = calibrated
    he = load_hand_eye(out / "hand_eye.yaml")
    assert np.allclose(he.tcp_T_cam, outcome.solution.hand_eye.tcp_T_cam, atol=1e-9)
    assert he.method == "tsai" and he.camera_serial == "sim" and he.residuals["held_out_mm"] > 0
    assert load_intrinsics(out / "intrinsics.yaml") == outcome.solution.intrinsics.intrinsics
    assert (out / "report.txt").read_text().startswith("Calibration report")
    assert len(list((out / "views").glob("view_*.png"))) == 20
    assert (out / "board.png").is_file() and (out / "board.pdf").is_file()


def test_the_scene_is_restored_after_calibrating(calibrated):
    _, world, _, _ = calibrated
    assert world.scene is None or not any(p.name == "charuco_board" for p in world.scene.patches)


def test_a_board_that_is_never_visible_is_refused(tmp_path):
    # the board is not where the config says: the views see only the table
    config = with_overrides(load_config(), calibration={"poses": 5})
    world, arm, camera = _sim(config)
    try:
        flow = CalibrationFlow(config, arm, camera, tmp_path, sim_world=None)
        flow.capture()
        with pytest.raises(CalibrationError, match="board was not usable in any of 5 views") as e:
            flow.solve()
        assert "calibration.board_centre" in str(e.value)
    finally:
        camera.close()
        arm.close()


def test_wizard_steps_board_check_and_plan(tmp_path):
    config = load_config()
    world, arm, camera = _sim(config)
    try:
        flow = CalibrationFlow(config, arm, camera, tmp_path, sim_world=world)
        board = flow.run_step("board", lambda r: None)
        assert board.ok and board.rows[0][0] == 24 and board.image.is_file()
        plan = flow.run_step("plan", lambda r: None)
        assert plan.ok and len(plan.rows) == 20
        with pytest.raises(CalibrationError, match="nothing captured yet"):
            flow.run_step("solve", lambda r: None)
        (tmp_path / "hand_eye.yaml").write_text("an older calibration\n")
        flow.abandon()
        assert not any(p.name == "charuco_board" for p in (world.scene.patches if world.scene else []))
        # an abandoned wizard leaves nothing behind (#24), and the older calibration stays
        assert not board.image.exists() and not (tmp_path / "wizard").exists()
        assert (tmp_path / "hand_eye.yaml").read_text() == "an older calibration\n"
    finally:
        camera.close()
        arm.close()


def test_cli_headless_sim(tmp_path, capsys):
    from fitngp.cli import main

    cfg = tmp_path / "cal.yaml"
    from fitngp.config import DEFAULT_CONFIG

    cfg.write_text(f"extends: {DEFAULT_CONFIG}\ncalibration:\n  poses: 8\n")
    assert main(["calibrate", "--config", str(cfg), "--headless", "--sim", "--out", str(tmp_path / "out")]) == 0
    text = capsys.readouterr().out
    assert "hand-eye tcp_T_cam (tsai, 8 poses)" in text and "AX=XB residual" in text
    assert (tmp_path / "out" / "hand_eye.yaml").is_file()


def test_cli_refuses_inconsistent_data_with_exit_2(tmp_path, capsys):
    from fitngp.cli import main
    from fitngp.config import DEFAULT_CONFIG

    cfg = tmp_path / "strict.yaml"
    # thresholds no real data meets: the methods "disagree", and the CLI says what to check
    cfg.write_text(f"extends: {DEFAULT_CONFIG}\ncalibration:\n  poses: 6\n  max_disagreement_mm: 0.00001\n"
                   "  max_disagreement_deg: 0.000001\n")
    assert main(["calibrate", "--config", str(cfg), "--headless", "--sim", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "hand-eye methods disagree" in err and "board did not move" in err
    assert not (tmp_path / "out" / "hand_eye.yaml").exists()
