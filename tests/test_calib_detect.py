"""ChArUco detection and per-view PnP on synthetic (homography-warped) board images."""

from __future__ import annotations

import numpy as np
import pytest

from fitngp.calibration.board import board_pose_on_table, render_board_view
from fitngp.calibration.config import BoardConfig
from fitngp.calibration.detect import analyse_view, detect_board, solve_view_pose
from fitngp.camera import Intrinsics
from fitngp.errors import InputError
from fitngp.geometry import invert, look_at, pose_error

INTR = Intrinsics(554.26, 554.26, 320.2, 239.1, 640, 480)
CFG = BoardConfig()
BOARD = board_pose_on_table(CFG, (0.45, 0.0, 0.0))


def _view(eye, target=(0.45, 0.0, 0.0), noise=2.0, seed=0):
    base_T_cam = look_at(np.asarray(eye, float), np.asarray(target, float), up_hint=(1, 0, 0))
    cam_T_board = invert(base_T_cam) @ BOARD
    img = render_board_view(CFG, INTR.K, cam_T_board, (640, 480), noise_std=noise, rng=np.random.default_rng(seed))
    return img, cam_T_board


@pytest.mark.parametrize("eye", [(0.45, 0.0, 0.35), (0.30, 0.08, 0.30), (0.55, -0.12, 0.32)])
def test_pnp_recovers_the_board_pose(eye):
    img, truth = _view(eye)
    v = analyse_view(0, img, CFG, INTR)
    assert v.ok, v.reason
    assert v.n_corners == 24
    assert v.rms_px < 0.3
    mm, deg = pose_error(v.cam_T_board, truth)
    assert mm < 0.6 and deg < 0.3


def test_board_never_visible_is_rejected_with_the_reason():
    img, _ = _view((0.45, 0.0, 0.35), target=(0.45, 0.6, 0.0))  # looking away, off the board
    v = analyse_view(3, img, CFG, INTR)
    assert not v.ok and v.cam_T_board is None
    assert "board not found" in v.reason and "0 corners" in v.reason


def test_board_mostly_out_of_view_is_rejected_with_the_count():
    img, _ = _view((0.45, 0.19, 0.33), target=(0.45, 0.19, 0.0))  # only one row of the board in view
    det = detect_board(img, CFG)
    assert 0 < det.n_corners < 8
    v = analyse_view(1, img, CFG, INTR, min_corners=8)
    assert f"only {det.n_corners} ChArUco corners" in v.reason and "min_corners" in v.reason


def test_pnp_needs_four_corners_and_images_must_be_uint8():
    img, _ = _view((0.45, 0.0, 0.35))
    det = detect_board(img, CFG)
    few = type(det)(det.corners[:3], det.ids[:3], det.object_points[:3], det.n_markers, det.image_size)
    with pytest.raises(InputError, match="at least 4 corners"):
        solve_view_pose(few, INTR)
    with pytest.raises(InputError, match="uint8"):
        detect_board(img.astype(np.float32), CFG)
