"""Calibration pose planning: diverse, board in view, no near-duplicates, feasibility honoured."""

from __future__ import annotations

import numpy as np
import pytest

from fitngp.calibration.board import board_pose_on_table
from fitngp.calibration.config import BoardConfig
from fitngp.calibration.detect import CalibrationError
from fitngp.calibration.handeye import motion_diversity
from fitngp.calibration.planning import (
    board_outline,
    is_near_duplicate,
    plan_calibration_poses,
    reject_near_duplicates,
    sees_board,
)
from fitngp.camera import Intrinsics
from fitngp.geometry import invert, make_T, rotation_angle_deg

INTR = Intrinsics(554.26, 554.26, 319.5, 239.5, 640, 480)
CFG = BoardConfig()
BOARD = board_pose_on_table(CFG, (0.45, 0.0, 0.0))
X_NOM = make_T(np.eye(3), [0.0, -0.06, 0.04])


def test_twenty_diverse_poses_that_all_see_the_board():
    plan = plan_calibration_poses(CFG, BOARD, X_NOM, INTR, 20)
    assert len(plan) == 20
    outline = board_outline(CFG, BOARD)
    for p in plan:
        assert sees_board(p.base_T_cam, outline, INTR)
        assert np.allclose(p.base_T_tcp @ X_NOM, p.base_T_cam)
        assert all(abs(a) <= 25.0 + 1e-9 for a in p.angles_deg)
        assert 0.30 <= p.distance_m <= 0.40
    angles = np.array([p.angles_deg for p in plan])
    # rotation diversity: each camera axis is used over most of its ±25° range
    assert np.all(angles.max(axis=0) - angles.min(axis=0) > 35.0)
    d = motion_diversity([p.base_T_tcp for p in plan])
    assert d.max_rotation_deg > 40 and d.axis_spread_deg > 60
    # no near-duplicates
    for i, p in enumerate(plan):
        others = [q.base_T_cam for j, q in enumerate(plan) if j != i]
        assert not is_near_duplicate(p.base_T_cam, others, 20.0, 5.0)


def test_planning_is_deterministic_and_ordered_for_short_moves():
    a = plan_calibration_poses(CFG, BOARD, X_NOM, INTR, 15, seed=4)
    b = plan_calibration_poses(CFG, BOARD, X_NOM, INTR, 15, seed=4)
    assert all(np.array_equal(p.base_T_cam, q.base_T_cam) for p, q in zip(a, b))
    steps = [rotation_angle_deg(p.base_T_cam[:3, :3], q.base_T_cam[:3, :3]) for p, q in zip(a, a[1:])]
    assert np.mean(steps) < 40.0


def test_infeasible_poses_are_skipped_and_too_many_refusals_are_reported():
    # the cell refuses every pose whose camera is below 0.3 m (e.g. its safety box)
    def high_enough(p):
        return p.base_T_cam[2, 3] > 0.30

    plan = plan_calibration_poses(CFG, BOARD, X_NOM, INTR, 15, feasible=high_enough)
    assert all(p.base_T_cam[2, 3] > 0.30 for p in plan)
    with pytest.raises(CalibrationError, match="refused as unreachable or unsafe"):
        plan_calibration_poses(CFG, BOARD, X_NOM, INTR, 15, feasible=lambda p: False)


def test_a_board_that_cannot_be_seen_whole_is_refused_with_the_fix():
    with pytest.raises(CalibrationError, match="widen calibration.distance_m"):
        plan_calibration_poses(CFG, BOARD, X_NOM, INTR, 20, distance_m=(0.12, 0.14))
    with pytest.raises(CalibrationError, match="at least 3 poses"):
        plan_calibration_poses(CFG, BOARD, X_NOM, INTR, 2)


def test_near_duplicates_are_rejected():
    T0 = invert(BOARD)
    near = T0 @ make_T(np.eye(3), [0.005, 0, 0])
    far = T0 @ make_T(np.eye(3), [0.05, 0, 0])
    kept, rejected = reject_near_duplicates([T0, near, far, T0])
    assert kept == [0, 2] and rejected == [1, 3]
