"""End to end on synthetic images (no simulator): plan → render by homography → detect →
intrinsics → hand-eye → validation against the truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fitngp.calibration.board import board_pose_on_table, render_board_view
from fitngp.calibration.config import BoardConfig
from fitngp.calibration.detect import CalibrationError, analyse_view, with_pose
from fitngp.calibration.handeye import calibrate_hand_eye
from fitngp.calibration.intrinsics import calibrate_intrinsics, factory_intrinsics, intrinsics_error
from fitngp.calibration.planning import plan_calibration_poses
from fitngp.calibration.validate import camera_pose_errors, format_report
from fitngp.camera import Intrinsics
from fitngp.geometry import invert, make_T, pose_error

CFG = BoardConfig()
BOARD = board_pose_on_table(CFG, (0.45, 0.0, 0.0))
TRUE_K = Intrinsics(554.26, 554.26, 320.2, 239.1, 640, 480)
NOMINAL_K = Intrinsics(554.26, 554.26, 319.5, 239.5, 640, 480)
X_NOM = make_T(np.eye(3), [0.0, -0.06, 0.04])
# the true hand-eye is off the nominal by ~2 mm and 0.5°, as in the simulated cell
X_TRUE = X_NOM @ make_T(Rotation.from_rotvec(np.radians(0.5) * np.array([0.6, -0.64, 0.48])).as_matrix(),
                        [0.0012, -0.0011, 0.0012])


@pytest.fixture(scope="module")
def session():
    rng = np.random.default_rng(5)
    plan = plan_calibration_poses(CFG, BOARD, X_NOM, NOMINAL_K, 20)
    views, arm, true_cams = [], [], []
    for i, p in enumerate(plan):
        # the arm lands 0.2 mm / 0.02° off the planned flange pose; it reports the planned one + encoder noise
        landed = p.base_T_tcp @ make_T(Rotation.from_rotvec(rng.normal(0, np.radians(0.02), 3)).as_matrix(),
                                       rng.normal(0, 0.0002, 3))
        base_T_cam = landed @ X_TRUE
        img = render_board_view(CFG, TRUE_K.K, invert(base_T_cam) @ BOARD, (640, 480), noise_std=2.5, rng=rng)
        views.append(analyse_view(i, img, CFG, None))
        arm.append(p.base_T_tcp)
        true_cams.append(base_T_cam)
    return views, np.array(arm), np.array(true_cams)


def test_intrinsics_within_half_a_percent(session):
    views, _, _ = session
    r = calibrate_intrinsics(views, (640, 480), guess=NOMINAL_K)
    err = intrinsics_error(r.intrinsics, TRUE_K)
    assert err["fx_rel"] < 0.005 and err["fy_rel"] < 0.005
    assert err["cx_px"] < 0.005 * 640 and err["cy_px"] < 0.005 * 480
    assert r.rms_px < 0.3 and len(r.per_view_rms_px) == 20
    assert r.std_f_px[0] / r.intrinsics.fx < 0.005


def test_hand_eye_within_half_a_millimetre_and_a_tenth_of_a_degree(session):
    views, arm, true_cams = session
    intr = calibrate_intrinsics(views, (640, 480), guess=NOMINAL_K)
    posed = [with_pose(v, intr.intrinsics) for v in views]
    assert all(v.ok for v in posed)
    r = calibrate_hand_eye(arm, [v.cam_T_board for v in posed])
    mm, deg = pose_error(r.tcp_T_cam, X_TRUE)
    assert mm < 0.5 and deg < 0.1, (mm, deg)
    # calibrated beats nominal on the camera poses a scan would compute
    nominal = camera_pose_errors(arm, X_NOM, true_cams)
    calibrated = camera_pose_errors(arm, r.tcp_T_cam, true_cams)
    assert calibrated.mean_mm < 0.5 * nominal.mean_mm and calibrated.mean_deg < 0.5 * nominal.mean_deg
    text = format_report(posed, intr, r, {"nominal hand-eye": nominal.line(), "calibrated": calibrated.line()})
    assert "AX=XB residual" in text and "held-out" in text and "park" in text


def test_factory_intrinsics_give_per_view_errors(session):
    views, _, _ = session
    r = factory_intrinsics(views, TRUE_K)
    assert r.source == "factory" and len(r.per_view_rms_px) == 20 and r.rms_px < 0.3


def test_a_board_never_visible_is_refused(session):
    blank = np.full((480, 640, 3), 128, np.uint8)
    views = [analyse_view(i, blank, CFG, TRUE_K) for i in range(20)]
    assert all("board not found" in v.reason for v in views)
    with pytest.raises(CalibrationError, match="only 0 usable board view"):
        calibrate_intrinsics(views, (640, 480))
    text = format_report(views, None, None)
    assert "0 usable" in text and "view 19: rejected" in text


def test_reprojection_refinement_stays_on_the_truth_and_can_replace_the_result(session):
    from fitngp.calibration.handeye import refine_hand_eye, with_hand_eye

    views, arm, _ = session
    intr = calibrate_intrinsics(views, (640, 480))
    posed = [with_pose(v, intr.intrinsics) for v in views]
    C = np.array([v.cam_T_board for v in posed])
    r = calibrate_hand_eye(arm, C)
    k = intr.intrinsics
    X, B, rms = refine_hand_eye(arm, [v.detection.corners for v in posed], [v.detection.object_points for v in posed],
                                k.K, np.asarray(k.dist), r.tcp_T_cam, r.base_T_board)
    assert rms < 0.5
    mm, deg = pose_error(X, X_TRUE)
    assert mm < 0.5 and deg < 0.1, (mm, deg)
    assert pose_error(B, BOARD)[0] < 1.0
    replaced = with_hand_eye(r, arm, C, X, "tsai+refined")
    assert replaced.method == "tsai+refined" and np.array_equal(replaced.tcp_T_cam, X)
    assert "tsai" in replaced.agreement and replaced.board_spread_mm < 1.0
