"""Scan planning: viewpoints, IK, ruckig segments and the safety checks (no arm moves here)."""

import numpy as np
import pytest

from fitngp.cell.config import ScanConfig
from fitngp.cell.scan.ik import IKSolver, batch_fk
from fitngp.cell.scan.plan import NotEnoughViews, check_plan, order_views, plan_scan
from fitngp.cell.scan.safety import StartMismatch, UnsafePlan
from fitngp.cell.scan.trajectory import motion_limits, rest_to_rest
from fitngp.cell.scan.viewpoints import (
    hemisphere_viewpoints,
    random_subset,
    reference_view,
    select_viewpoints,
    within_coverage,
)
from fitngp.config import Config, with_overrides
from fitngp.drivers.kinematics import Kinematics
from fitngp.geometry import rotation_angle_deg

DT = 0.002  # 500 Hz


@pytest.fixture(scope="module")
def config():
    return Config()


@pytest.fixture(scope="module")
def plan78(config):
    return plan_scan(config, np.array(config.arm.home), dt=DT)


def test_viewpoints_look_at_the_centre_with_consistent_up():
    scan = ScanConfig()
    views = hemisphere_viewpoints(scan)
    assert len(views) == 78 == sum(scan.views_per_ring)
    assert [v.index for v in views] == list(range(78))
    c = np.array(scan.centre)
    for v in views:
        T = v.base_T_cam
        assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)
        assert np.isclose(np.linalg.norm(T[:3, 3] - c), scan.radius, atol=1e-12)
        # the optical axis (OpenCV z) goes through the centre
        to_c = (c - T[:3, 3]) / np.linalg.norm(c - T[:3, 3])
        assert np.allclose(T[:3, 2], to_c, atol=1e-12)
        # image up (-y) leans toward the base (-x), the same rule for every view, never sideways
        up = -T[:3, 1]
        assert up[0] < 0 and abs(up[1]) < 0.9
        assert np.isclose(v.elevation_deg, np.degrees(np.arcsin(v.direction[2])), atol=1e-9)


def test_reduced_scans_random_and_coverage():
    views = hemisphere_viewpoints(ScanConfig())
    sub = random_subset(views, 20, seed=3)
    assert len(sub) == 20 and len({v.index for v in sub}) == 20
    assert [v.index for v in sub] == sorted(v.index for v in sub)
    assert [v.index for v in random_subset(views, 20, seed=3)] == [v.index for v in sub]
    ref = reference_view(views)
    assert ref.elevation_deg == max(v.elevation_deg for v in views)
    cov = within_coverage(views, ref, 30.0)
    assert 0 < len(cov) < len(views)
    for v in views:
        ang = np.degrees(np.arccos(np.clip(np.dot(v.direction, ref.direction), -1, 1)))
        assert (v in cov) == (ang <= 30.0 + 1e-9)
    assert len(select_viewpoints(ScanConfig(views=20, seed=3))) == 20
    assert len(select_viewpoints(ScanConfig(coverage_deg=30.0))) == len(cov)


def test_batch_fk_matches_pinocchio():
    rng = np.random.default_rng(1)
    q = rng.uniform(-np.pi, np.pi, (50, 6))
    kin = Kinematics("ur5e")
    T = batch_fk(q)
    for i in range(50):
        assert np.abs(T[i] - kin.fk(q[i])).max() < 1e-12


def test_ik_solves_reachable_poses_near_the_seed():
    rng = np.random.default_rng(2)
    ik = IKSolver()
    home = np.array(Config().arm.home)
    for _ in range(20):
        q_true = home + rng.uniform(-0.3, 0.3, 6)
        r = ik.solve(ik.fk(q_true), home)
        assert r.ok, r.reason
        assert r.position_error_m < 1e-9 and r.rotation_error_rad < 1e-8
        T = ik.fk(r.q)
        assert np.abs(T[:3, 3] - ik.fk(q_true)[:3, 3]).max() < 1e-9
        assert np.abs(r.q - q_true).max() < 1e-6  # the seed's branch: the same solution


def test_ik_refuses_a_wrist_flip_and_an_unreachable_pose():
    ik = IKSolver()
    home = np.array(Config().arm.home)
    q_flip = home.copy()
    q_flip[4] = -q_flip[4]  # wrist 2 through zero: another branch
    r = ik.solve(ik.fk(q_flip), home)
    assert not r.ok and ("flip" in r.reason or "jump" in r.reason or "singular" in r.reason)
    far = ik.fk(home)
    far[:3, 3] = [1.5, 0.0, 0.3]
    r = ik.solve(far, home)
    assert not r.ok and "reach" in r.reason


def test_order_is_ring_by_ring_serpentine_and_short():
    views = hemisphere_viewpoints(ScanConfig())
    order = order_views(views)
    assert sorted(v.index for v in order) == list(range(78))
    elev = [v.elevation_deg for v in order]
    assert elev == sorted(elev, reverse=True)  # highest ring first, one ring at a time
    pos = np.array([v.position for v in order])
    path = np.linalg.norm(np.diff(pos, axis=0), axis=1).sum()
    naive = np.linalg.norm(np.diff(np.array([v.position for v in views]), axis=0), axis=1).sum()
    assert path < naive


def test_rest_to_rest_segment_within_limits_and_exact_at_the_goal(config):
    lim = motion_limits(config.arm)
    q0 = np.array(config.arm.home)
    q1 = q0 + np.array([0.4, -0.2, 0.3, 0.0, 0.1, -0.5])
    tr = rest_to_rest(q0, q1, lim, DT, dwell_s=0.1)
    assert np.array_equal(tr.q[0], q0) and np.array_equal(tr.q[-1], q1)
    assert np.all(tr.qd[0] == 0) and np.all(tr.qd[-1] == 0) and np.all(tr.qdd[-1] == 0)
    assert np.all(tr.q[-50:] == q1)  # 0.1 s of rest at the goal
    assert np.abs(tr.qd).max() <= config.arm.max_velocity * (1 + 1e-6)
    assert np.abs(np.diff(tr.q, axis=0)).max() / DT <= config.arm.max_velocity * (1 + 1e-6)
    assert np.abs(tr.qdd).max() <= config.arm.max_acceleration * (1 + 1e-6)
    assert np.abs(np.diff(tr.qdd, axis=0)).max() / DT <= config.arm.max_jerk * (1 + 1e-6)


def test_78_view_plan_every_500hz_sample_within_limits_and_workspace(plan78, config):
    plan = plan78
    assert len(plan) == 78 and not plan.skipped
    assert sorted(plan.view_indices) == list(range(78))
    arm, cell = config.arm, config.cell
    q_prev = np.array(arm.home)
    lo, hi = np.array(arm.joint_lower), np.array(arm.joint_upper)
    tcp_T_cam = plan.tcp_T_cam
    kin = Kinematics("ur5e")
    for m in plan.moves:
        tr = m.trajectory
        assert tr.dt == DT
        assert np.abs(tr.q[0] - q_prev).max() < 1e-12
        assert np.all(tr.q >= lo) and np.all(tr.q <= hi)
        tol = 1 + 1e-6
        assert np.abs(tr.qd).max() <= arm.max_velocity * tol
        assert np.abs(np.diff(tr.q, axis=0)).max() / DT <= arm.max_velocity * tol
        assert np.abs(tr.qdd).max() <= arm.max_acceleration * tol
        assert np.abs(np.diff(tr.qd, axis=0)).max() / DT <= arm.max_acceleration * tol
        assert np.abs(np.diff(tr.qdd, axis=0)).max() / DT <= arm.max_jerk * tol
        T = batch_fk(tr.q)
        cam = T @ tcp_T_cam
        for pts in (T[:, :3, 3], cam[:, :3, 3]):
            assert np.all(pts >= np.array(cell.workspace_min)) and np.all(pts <= np.array(cell.workspace_max))
            assert pts[:, 2].min() >= cell.table_z + cell.table_margin
        # the goal puts the camera on its viewpoint (nominal kinematics), to a micrometre
        goal = kin.fk(tr.q[-1]) @ tcp_T_cam
        assert np.abs(goal[:3, 3] - m.waypoint.view.base_T_cam[:3, 3]).max() < 1e-6
        assert rotation_angle_deg(goal[:3, :3], m.waypoint.view.base_T_cam[:3, :3]) < 1e-5
        assert abs(m.settle_s - config.scan.settle_s) < 1e-9
        q_prev = tr.q[-1]
    # no wrist flip between consecutive views
    qs = np.array([m.waypoint.q for m in plan.moves])
    assert np.all(np.sign(np.sin(qs[:, 4])) == np.sign(np.sin(qs[0, 4])))
    assert np.abs(np.diff(qs, axis=0)).max() < config.scan.ik_max_joint_step_rad
    assert plan.arm_time_s == pytest.approx(plan.motion_s + plan.settle_total_s + 78 * config.scan.capture_s)


def test_unreachable_views_are_named_and_skipped(config):
    big = with_overrides(config, scan={"radius": 0.55})
    plan = plan_scan(big, np.array(config.arm.home), dt=DT)
    assert plan.skipped, "a 0.55 m hemisphere around (0.45, 0, 0) is partly out of a UR5e's reach"
    names = {s.index for s in plan.skipped}
    assert names.isdisjoint(plan.view_indices)
    assert names | set(plan.view_indices) == set(range(78))
    assert all(s.reason for s in plan.skipped)
    assert any("reach" in s.reason for s in plan.skipped)
    assert str(plan.skipped[0].index) in plan.summary()
    huge = with_overrides(config, scan={"radius": 1.2})
    with pytest.raises(NotEnoughViews, match="min_views"):
        plan_scan(huge, np.array(config.arm.home), dt=DT)


def test_views_below_the_table_margin_are_skipped_as_unsafe(config):
    high_table = with_overrides(config, cell={"table_z": 0.16}, scan={"min_views": 1})
    plan = plan_scan(high_table, np.array(config.arm.home), dt=DT)
    unsafe = [s for s in plan.skipped if s.reason.startswith("unsafe")]
    assert unsafe and all("table" in s.reason for s in unsafe)
    assert {s.index for s in unsafe}.isdisjoint(plan.view_indices)
    floor = 0.16 + config.cell.table_margin
    for m in plan.moves:
        T = batch_fk(m.trajectory.q)
        assert T[:, 2, 3].min() >= floor and (T @ plan.tcp_T_cam)[:, 2, 3].min() >= floor


def test_a_plan_that_fails_a_check_is_refused(plan78, config):
    with pytest.raises(StartMismatch):
        check_plan(plan78, np.array(config.arm.home) + np.array([0, 0, 0.02, 0, 0, 0]))
    check_plan(plan78, np.array(config.arm.home) + 0.005)  # within 0.01 rad
    bad = plan78.replan(np.array(config.arm.home))
    tr = bad.moves[3].trajectory
    tr.q[len(tr.q) // 2, 1] += 0.05  # a jump no real arm can make
    with pytest.raises(UnsafePlan, match="view"):
        check_plan(bad, np.array(config.arm.home))


def test_replan_keeps_the_goals_and_skips_captured_views(plan78, config):
    start = plan78.moves[10].waypoint.q + 0.003
    re = plan78.replan(start, skip_views=plan78.view_indices[:11])
    assert re.view_indices == plan78.view_indices[11:]
    for a, b in zip(re.moves, plan78.moves[11:]):
        assert np.array_equal(a.waypoint.q, b.waypoint.q)
    assert np.array_equal(re.moves[0].trajectory.q[0], start)


def test_a_calibrated_hand_eye_file_replaces_the_nominal_mount(config, tmp_path):
    from fitngp.calibration.store import save_hand_eye
    from fitngp.cell.scan.plan import nominal_tcp_T_cam
    from fitngp.geometry import from_xyz_quat

    X = from_xyz_quat((0.002, -0.058, 0.041, 0.0, 0.0, 0.0087265, 0.9999619))
    save_hand_eye(tmp_path / "he.yaml", X, "tsai")
    cfg = with_overrides(config, camera={"hand_eye_file": str(tmp_path / "he.yaml")}, scan={"views": 20})
    assert np.abs(nominal_tcp_T_cam(cfg) - X).max() < 1e-9
    plan = plan_scan(cfg, np.array(config.arm.home), dt=DT)
    assert np.abs(plan.tcp_T_cam - X).max() < 1e-9
    for m in plan.moves:
        assert np.abs(m.waypoint.base_T_cam[:3, 3] - m.waypoint.view.base_T_cam[:3, 3]).max() < 1e-6
