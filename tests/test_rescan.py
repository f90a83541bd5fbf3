"""Confidence, next best views and the rescan stage.

Fast: the confidence's pieces (coverage falls with fewer views and rises where a view is added;
the logistic calibration and the reliability bins), and the next-best-view tour: chosen for what
the object lacks, within the per-round cap, and every 2 ms sample of it inside the joint, speed,
acceleration and jerk limits and the safe volume (checked here independently of the planner).
Slow: a whole tiny job with one rescan round, stopped mid-tour (the arm halts) and resumed to the
end of the round, with the record in poses.json.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest

from fitngp.config import load_config, with_overrides
from fitngp.fitting.catalogue import load_catalogue
from fitngp.fitting.confidence import Coverage, confidence, fit_weights, object_coverage, reliability
from fitngp.geometry import make_T

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def config():
    return load_config()


@pytest.fixture(scope="module")
def nut(config):
    cat = load_catalogue(config.resolve(config.objects.catalogue), 256, 0)
    return next(m for m in cat.models if m.name == "m8_nut")


def scan_poses(config, n: int | None = None):
    from fitngp.cell.scan.viewpoints import select_viewpoints
    from fitngp.sim.world import sim_intrinsics

    views = select_viewpoints(config.scan)
    if n is not None:
        views = views[:n]
    K = sim_intrinsics(config.camera.width, config.camera.height)
    return np.stack([v.base_T_cam for v in views]), [K] * len(views), K


def test_coverage_falls_with_fewer_views_and_a_chosen_view_adds_to_it(config, nut):
    T = make_T(np.eye(3), np.array([0.45, 0.0, 0.0034]))
    P_all, K_all, K = scan_poses(config)
    P_one, K_one, _ = scan_poses(config, 3)  # three views of the top ring's start: one side
    full = object_coverage(nut, T, P_all, K_all, config.fit, 0.0)
    few = object_coverage(nut, T, P_one, K_one, config.fit, 0.0)
    assert full.fraction() > few.fraction() + 0.2
    assert full.fraction(full.disc) > 0.8          # the hex faces: the spin's surface, seen from all round
    # the planner's best view for what the few views lack adds to the coverage
    from fitngp.cell.scan.nbv import Target, choose_views

    t = Target("m8_nut_1", "test", T[:3, 3], few.points, few.normals, few.deficits(), few.need)
    cfg = with_overrides(config, rescan={"max_views": 2, "views_per_target": 2})
    pick = choose_views(cfg, [t], K, round_no=1)
    assert 1 <= len(pick.views) <= 2 and pick.per_target["m8_nut_1"] == [v.index for v in pick.views]
    assert all(v.index >= 10000 for v in pick.views)    # rescan views are numbered apart from the scan's
    more = object_coverage(nut, T, np.concatenate([P_one, [v.base_T_cam for v in pick.views]]),
                           K_one + [K] * len(pick.views), config.fit, 0.0)
    assert more.fraction() > few.fraction() + 0.1


def test_deficits_and_fraction():
    c = Coverage(np.zeros((3, 3)), np.zeros((3, 3)), np.array([1.0, 1.0, 3.0]), np.array([0.0, 3.0, 1.0]), 3,
                 np.array([False, False, True]))
    assert np.allclose(c.deficits(), [1.0, 0.0, 2.0])
    assert c.fraction() == pytest.approx((0 + 1 + 3 / 3) / 5)
    assert c.fraction(c.disc) == pytest.approx(1 / 3)


def test_confidence_calibration_recovers_a_known_model_and_bins_it():
    rng = np.random.default_rng(0)
    X = np.column_stack([np.ones(4000), rng.uniform(0, 5, 4000), rng.uniform(0, 1, 4000), rng.integers(0, 2, 4000),
                         rng.uniform(0, 1, 4000), rng.uniform(0, 1, 4000)])
    w_true = np.array([-3.0, 1.0, 2.0, 1.0, 1.5, 0.5])
    y = rng.uniform(size=4000) < 1 / (1 + np.exp(-X @ w_true))
    w = fit_weights(X, y, l2=1e-3)
    assert np.allclose(w, w_true, atol=0.5)  # 4000 draws: the estimate is within its noise
    conf = np.array([confidence(x, w) for x in X])
    rows = reliability(conf, y)
    for r in rows:
        if r["n"] > 200:  # calibrated: each bin's rate near its mean confidence
            assert abs(r["within"] - r["mean_confidence"]) < 0.06
    assert sum(r["n"] for r in rows) == 4000


def test_the_rescan_tour_passes_the_scans_safety_checks_on_every_sample(config, nut):
    from fitngp.cell.scan.ik import batch_fk
    from fitngp.cell.scan.nbv import Target, choose_views, plan_rescan
    from fitngp.cell.scan.plan import check_plan

    # two unsure objects near the edges of the table, each seen by none of three views
    targets = []
    P_one, K_one, K = scan_poses(config, 3)
    for name, xy in (("a", (0.52, 0.08)), ("b", (0.38, -0.09))):
        T = make_T(np.eye(3), np.array([xy[0], xy[1], 0.0034]))
        cov = object_coverage(nut, T, P_one, K_one, config.fit, 0.0)
        targets.append(Target(name, "test", T[:3, 3], cov.points, cov.normals, cov.deficits(), cov.need))
    cfg = with_overrides(config, rescan={"max_views": 6, "views_per_target": 3})
    pick = choose_views(cfg, targets, K, round_no=1)
    assert 2 <= len(pick.views) <= 6
    assert all(len(v) <= 3 for v in pick.per_target.values()) and all(pick.per_target.values())
    start = np.asarray(config.arm.home, float)
    plan = plan_rescan(cfg, pick.views, start)
    check_plan(plan, start)  # the scan's own checks (they raise); then each property again, by hand
    lim = plan.limits
    prev = start
    for m in plan.moves:
        q, dt = m.trajectory.q, m.trajectory.dt
        assert np.abs(q[0] - prev).max() < 1e-9          # joined to the previous move
        assert np.all(q >= lim.lower - 1e-12) and np.all(q <= lim.upper + 1e-12)
        assert np.all(np.abs(np.diff(q, axis=0)) / dt <= lim.velocity * (1 + 1e-6) + 1e-9)
        assert np.all(np.abs(m.trajectory.qdd) <= lim.acceleration * (1 + 1e-6) + 1e-9)
        assert np.all(np.abs(np.diff(m.trajectory.qdd, axis=0)) / dt <= lim.jerk * (1 + 1e-6) + 1e-9)
        Tq, joints = batch_fk(q, config.arm.model, with_joints=True)
        cam = Tq[:, :3, :3] @ plan.tcp_T_cam[:3, 3] + Tq[:, :3, 3]
        floor = config.cell.table_z + config.cell.table_margin
        for pts in (Tq[:, :3, 3], cam, joints[:, 1], joints[:, 2], joints[:, 3], joints[:, 4]):
            assert np.all(pts[:, 2] >= floor)
            assert np.all(pts >= np.asarray(config.cell.workspace_min)) and np.all(
                pts <= np.asarray(config.cell.workspace_max))
        assert np.abs(q[-1] - m.waypoint.q).max() < 1e-12 and np.all(m.trajectory.qd[-1] == 0)
        prev = q[-1]
    assert {m.view_index for m in plan.moves} <= {v.index for v in pick.views}
    assert len({v.index for v in pick.views}) == len(pick.views)  # one name per view, across targets


def test_a_tour_the_safety_checks_refuse_is_not_run(config):
    """A target under the table's edge of the workspace: every candidate that would take the camera
    out of the box is dropped by the scan's checks before scoring, so no view is chosen."""
    from fitngp.cell.scan.nbv import choose_views, sphere_target

    cfg = with_overrides(config, cell={"workspace_max": (0.9, 0.9, 0.12)})  # nothing may rise above 12 cm
    t = sphere_target("x", "test", np.array([0.45, 0.0, 0.0]), 0.01, 0.0)
    pick = choose_views(cfg, [t], scan_poses(config, 1)[2], round_no=1)
    assert pick.views == [] and pick.reachable == 0 and pick.candidates > 0


def test_rescan_off_by_default_adds_a_stage_that_does_nothing(config):
    from fitngp.cell.machine import AFTER, Stage, State

    assert config.rescan.rounds == 0
    assert AFTER[Stage.FIT] is State.RESCANNING and AFTER[Stage.RESCAN] is State.DONE


@pytest.mark.slow
def test_stop_during_a_rescan_halts_the_arm_and_resume_finishes_the_round(tmp_path, monkeypatch):
    from fitngp.cell.cell import Cell
    from fitngp.cell.machine import State
    from fitngp.cell.progress import Progress
    from fitngp.config import load_config as load
    from fitngp.dataset import load_dataset

    monkeypatch.setenv("FITNGP_LOCK_DIR", str(tmp_path / "locks"))
    cfg = with_overrides(load(DATA / "rescan_tiny.yaml"), sim={"realtime": True})  # moves take real time
    cell = Cell.from_config(cfg, sim=True, runs_dir=tmp_path / "runs")
    seen: dict = {}

    def on_msg(m):
        # the arm is on its way to the tour's first view: stop it mid-move
        if isinstance(m, Progress) and m.stage == "rescan" and "moving to view" in m.message and m.k == 0 \
                and "t" not in seen:
            def stop_midway():
                import time

                time.sleep(0.3)   # the move is under way (the sim arm steps in real time here)
                seen["q_at_stop"] = np.array(cell.arm.joint_positions())
                cell.stop()
            seen["t"] = threading.Thread(target=stop_midway)
            seen["t"].start()

    cell.channel.subscribe(on_msg)
    try:
        from fitngp.cell.scan.nbv import plan_rescan, views_from_json

        cell.connect()
        assert cell.run_job() is State.STOPPED
        seen["t"].join()
        run = cell.run_dir
        q_stopped = np.array(cell.arm.joint_positions())
        assert np.abs(q_stopped - np.asarray(cfg.arm.home)).max() > 1e-3   # it had left home: stopped mid-move
        ds = load_dataset(run / "scan")
        assert [f.view_index for f in ds.frames if f.view_index >= 10000] == []   # nothing captured yet
        state = json.loads((run / "rescan" / "state.json").read_text())
        views = views_from_json(state["rounds"][0]["views"])
        assert views and not state["rounds"][0].get("captured")
        # the views the round's tour visits (the scan's checks may leave some out: a branch change)
        tour = plan_rescan(cfg, views, np.asarray(cfg.arm.home, float)).view_indices
        assert tour
        import time

        time.sleep(0.3)
        assert np.allclose(np.array(cell.arm.joint_positions()), q_stopped, atol=1e-3)  # the arm stays halted
        assert cell.resume() is State.DONE
        ds = load_dataset(run / "scan")
        assert sorted(f.view_index for f in ds.frames if f.view_index >= 10000) == sorted(tour)
        poses = json.loads((run / "poses.json").read_text())
        assert poses["rescan"]["rounds"] == 1 and poses["rescan"]["views_added"] == len(tour)
        assert all("rescan" in o and "confidence" in o for o in poses["objects"])
        assert json.loads((run / "run.json").read_text())["stages"]["rescan"]["status"] == "done"
    finally:
        cell.close()
