"""Executing scans on the simulated arm: the dataset, faults that keep every frame, and resume."""

import json

import numpy as np
import pytest

from fitngp.cell.scan import plan_scan, run_scan
from fitngp.config import Config, with_overrides
from fitngp.dataset import load_dataset
from fitngp.drivers.base import ArmDisconnected, CameraTimeout, Frame, ProtectiveStop, StaleState
from fitngp.drivers.kinematics import Kinematics
from fitngp.sim.arm import SimArm
from fitngp.sim.world import SimWorld, sim_intrinsics


class DotCamera:
    """A tiny deterministic camera: draws the scan centre where the TRUE pose projects it.
    Injected fault: ``timeout_at`` makes that capture call raise CameraTimeout (once)."""

    def __init__(self, world, centre, timeout_at=-1):
        self.world = world
        self.centre = np.asarray(centre, float)
        self.K = sim_intrinsics(32, 24)
        self.timeout_at = timeout_at
        self.calls = 0
        self.is_connected = False

    def connect(self):
        self.is_connected = True

    def close(self):
        self.is_connected = False

    def intrinsics(self):
        return self.K

    def capture(self):
        i = self.calls
        self.calls += 1
        if i == self.timeout_at:
            raise CameraTimeout(f"capture {i} timed out (test)")
        T = self.world.true_base_T_cam()
        p = np.linalg.inv(T) @ np.append(self.centre, 1.0)
        u = self.K.fx * p[0] / p[2] + self.K.cx
        v = self.K.fy * p[1] / p[2] + self.K.cy
        img = np.zeros((24, 32, 3), np.uint8)
        img[int(round(v)) % 24, int(round(u)) % 32] = 255
        return Frame(img, float(self.world.time), 8000.0, {"base_T_cam_true": T})


def cell(noise=0.0, views=0, **faults):
    cfg = with_overrides(Config(), sim={"errors": {"joint_noise_std_rad": noise}, "faults": faults},
                         scan={"views": views})
    world = SimWorld(cfg.sim, cfg.arm, cfg.camera)
    arm = SimArm(world)
    cam = DotCamera(world, cfg.scan.centre, timeout_at=faults.get("camera_timeout_at_view", -1))
    arm.connect()
    cam.connect()
    return cfg, world, arm, cam


def frames_of(root):
    return json.loads((root / "transforms.json").read_text())["frames"]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    cfg, world, arm, cam = cell()
    plan = plan_scan(cfg, arm.joint_positions())
    out = tmp_path_factory.mktemp("full")
    calls = []
    res = run_scan(arm, cam, plan, out, progress=lambda k, n, view_index, message: calls.append(
        (k, n, view_index, message)))
    return cfg, world, plan, out, res, calls


def test_78_view_scan_executes_and_writes_a_dataset(uninterrupted):
    cfg, world, plan, out, res, calls = uninterrupted
    assert res.complete and len(res.new) == 78 and res.captured == list(range(78))
    ds = load_dataset(out)
    assert len(ds) == 78
    assert [f.view_index for f in ds.frames] == list(range(78))
    kin = Kinematics("ur5e")
    tcp_T_cam = np.asarray(ds.meta["tcp_T_cam"])
    assert np.allclose(tcp_T_cam, plan.tcp_T_cam, atol=0)
    goals = {m.view_index: m.waypoint for m in plan.moves}
    for f in ds.frames:
        q = np.asarray(f.extra["joints"])
        # the stored pose is nominal FK of the recorded joints times the nominal hand-eye, to 1e-9
        assert np.abs(f.base_T_cam - kin.fk(q) @ tcp_T_cam).max() < 1e-9
        assert np.abs(np.asarray(f.extra["base_T_tcp"]) - kin.fk(q)).max() < 1e-12
        # and the arm reached the planned view (noise-free encoders here: exactly)
        assert np.abs(f.base_T_cam - goals[f.view_index].base_T_cam).max() < 1e-9
        assert ds.image(ds.frames.index(f)).shape == (24, 32, 3)
    # progress: before each move and after each capture, (k, n, view_index, message)
    assert calls[0][:2] == (0, 78) and calls[-1][:2] == (78, 78)
    assert [c[2] for c in calls[1::2]] == plan.view_indices
    # simulated arm time = the plan's motion + settle (the capture itself takes no sim time)
    assert world.time == pytest.approx(plan.motion_s + plan.settle_total_s, abs=1e-6)


def test_dataset_reloads_to_the_same_poses(uninterrupted):
    _, _, plan, out, _, _ = uninterrupted
    raw = frames_of(out)
    ds = load_dataset(out)
    gl = np.diag([1.0, -1.0, -1.0, 1.0])
    for f, r in zip(ds.frames, raw):
        assert np.abs(f.base_T_cam @ gl - np.asarray(r["transform_matrix"])).max() < 1e-9
        assert f.intrinsics == sim_intrinsics(32, 24)


def _resume_until_done(cfg, world, arm, cam, out, fault_type, clear):
    plan = plan_scan(cfg, arm.joint_positions())
    with pytest.raises(fault_type):
        run_scan(arm, cam, plan, out)
    on_disk = load_dataset(out)
    clear()
    # resume: re-plan from the arm's ACTUAL joints (it stopped mid-move); the same plan object
    # is also accepted (run_scan re-plans when the start or the captured views differ)
    plan2 = plan_scan(cfg, arm.joint_positions(), skip_views=[f.view_index for f in on_disk.frames])
    res = run_scan(arm, cam, plan2, out)
    assert res.complete
    return plan, on_disk, res


@pytest.mark.parametrize("k", [10])
def test_protective_stop_keeps_frames_and_resume_equals_uninterrupted(uninterrupted, tmp_path, k):
    _, _, full_plan, full_out, _, _ = uninterrupted
    cfg, world, arm, cam = cell(protective_stop_at_view=k)
    plan, on_disk, res = _resume_until_done(cfg, world, arm, cam, tmp_path, ProtectiveStop,
                                            arm.clear_protective_stop)
    # frames 0..k-1 of the scan order were on disk and valid when the stop came
    assert [f.view_index for f in on_disk.frames] == sorted(plan.view_indices[:k])
    for i, f in enumerate(on_disk.frames):
        assert on_disk.image(i).shape == (24, 32, 3)
        assert (tmp_path / f.file_path).is_file()
    assert sorted(res.new) == sorted(plan.view_indices[k:])
    # the final dataset equals the uninterrupted one: same files, same poses
    a, b = frames_of(full_out), frames_of(tmp_path)
    assert [f["file_path"] for f in a] == [f["file_path"] for f in b]
    names = [sorted(p.name for p in (root / "images").iterdir()) for root in (full_out, tmp_path)]
    assert names[0] == names[1] and len(names[0]) == 78
    for fa, fb in zip(a, b):
        assert fa["fitngp"]["view_index"] == fb["fitngp"]["view_index"]
        assert np.abs(np.asarray(fa["transform_matrix"]) - np.asarray(fb["transform_matrix"])).max() < 1e-9
        assert np.abs(np.asarray(fa["fitngp"]["joints"]) - np.asarray(fb["fitngp"]["joints"])).max() < 1e-9


def test_disconnect_and_camera_timeout_keep_frames_and_resume(tmp_path):
    cfg, world, arm, cam = cell(views=24, disconnect_at_view=5)
    _, on_disk, res = _resume_until_done(cfg, world, arm, cam, tmp_path / "a", ArmDisconnected, arm.connect)
    assert len(on_disk) == 5 and len(load_dataset(tmp_path / "a")) == 24
    cfg, world, arm, cam = cell(views=24, camera_timeout_at_view=7)
    _, on_disk, res = _resume_until_done(cfg, world, arm, cam, tmp_path / "b", CameraTimeout, lambda: None)
    assert len(on_disk) == 7 and len(load_dataset(tmp_path / "b")) == 24
    cfg, world, arm, cam = cell(views=24, stall_at_view=3)
    _, on_disk, res = _resume_until_done(cfg, world, arm, cam, tmp_path / "c", StaleState, arm.connect)
    assert len(on_disk) == 3 and len(load_dataset(tmp_path / "c")) == 24


def test_resume_with_the_old_plan_replans_from_the_actual_joints(tmp_path):
    cfg, world, arm, cam = cell(views=24, noise=2e-5, protective_stop_at_view=4)
    plan = plan_scan(cfg, arm.joint_positions())
    with pytest.raises(ProtectiveStop):
        run_scan(arm, cam, plan, tmp_path)
    arm.clear_protective_stop()
    q_stopped = world.q.copy()
    assert np.abs(q_stopped - plan.moves[4].waypoint.q).max() > 0.01  # it stopped mid-move
    res = run_scan(arm, cam, plan, tmp_path)  # the stale plan: run_scan re-plans itself
    assert res.complete and res.plan is not plan
    assert np.abs(res.plan.start_q - q_stopped).max() < 1e-3  # from the reading (noise), not the plan
    assert res.plan.view_indices == plan.view_indices[4:]
    ds = load_dataset(tmp_path)
    assert [f.view_index for f in ds.frames] == sorted(plan.view_indices)
    # with encoder noise the poses agree with the planned ones to the noise (micrometres)
    goals = {m.view_index: m.waypoint.base_T_cam for m in plan.moves}
    for f in ds.frames:
        assert np.linalg.norm(f.base_T_cam[:3, 3] - goals[f.view_index][:3, 3]) < 1e-4


def test_should_stop_ends_the_scan_between_views(tmp_path):
    cfg, world, arm, cam = cell(views=24)
    plan = plan_scan(cfg, arm.joint_positions())
    n = {"k": 0}

    def should_stop():
        n["k"] += 1
        return n["k"] > 6

    res = run_scan(arm, cam, plan, tmp_path, should_stop=should_stop)
    assert not res.complete and len(res.new) == 6 and len(load_dataset(tmp_path)) == 6
