"""The scan on the full simulated cell (SimArm + SimCamera renderer) and `fitngp sim render`."""

import json

import numpy as np

from fitngp.cell.drivers import build_drivers
from fitngp.cell.scan import plan_scan, run_scan
from fitngp.cli import main
from fitngp.config import Config, with_overrides
from fitngp.dataset import load_dataset
from fitngp.geometry import invert
from fitngp.sim.truth import load_truth, read_truth_view


def test_stored_pose_and_intrinsics_project_points_where_the_renderer_drew_them(tmp_path):
    # a perfect cell (no kinematic or hand-eye error), so the stored pose is the true one and the
    # camera-axes convention (OpenCV inside, OpenGL in transforms.json) is all that is tested
    cfg = with_overrides(Config(), camera={"width": 160, "height": 120},
                         sim={"errors": {"joint_offset_std_rad": 0.0, "joint_noise_std_rad": 0.0,
                                         "hand_eye_translation_mm": 0.0, "hand_eye_rotation_deg": 0.0}},
                         scan={"views": 3, "min_views": 3, "seed": 5})
    arm, camera, _ = build_drivers(cfg)
    arm.connect()
    camera.connect()
    world = arm.world
    true_poses = {}
    plan = plan_scan(cfg, arm.joint_positions())
    res = run_scan(arm, camera, plan, tmp_path,
                   on_frame=lambda vi, frame, T: true_poses.setdefault(vi, frame.info["base_T_cam_true"]))
    assert res.complete
    ds = load_dataset(tmp_path)
    scene = world.scene
    hits = 0
    for f in ds.frames:
        assert np.abs(f.base_T_cam - true_poses[f.view_index]).max() < 1e-9
        K = f.intrinsics
        render = camera._renderer.render(true_poses[f.view_index], K)  # the renderer's own depth and mask
        cam_T_base = invert(f.base_T_cam)
        # a table point: the rendered z-depth at its projection is its depth in the stored camera frame
        for dx, dy in ((0.0, 0.0), (0.03, -0.04), (-0.05, 0.02)):
            P = np.array([scene.centre[0] + dx, scene.centre[1] + dy, scene.table_z, 1.0])
            p = cam_T_base @ P
            u, v = K.fx * p[0] / p[2] + K.cx, K.fy * p[1] / p[2] + K.cy
            ui, vi = int(round(u)), int(round(v))
            if render.mask[vi, ui] == 0:  # table, not an object, at that pixel
                assert abs(render.depth[vi, ui] - p[2]) < 2e-3 * p[2]
                hits += 1
        # each object's centre projects onto that object's pixels in the mask
        for j, o in enumerate(scene.objects):
            p = cam_T_base @ np.append(o.base_T_obj[:3, 3], 1.0)
            u, v = K.fx * p[0] / p[2] + K.cx, K.fy * p[1] / p[2] + K.cy
            if 0 <= u < K.width and 0 <= v < K.height:
                win = render.mask[max(0, int(v) - 1):int(v) + 2, max(0, int(u) - 1):int(u) + 2]
                assert (win == j + 1).any(), f"view {f.view_index}: object {o.name} not at ({u:.1f}, {v:.1f})"
                hits += 1
    assert hits >= 6


def test_sim_render_command_writes_dataset_and_truth(tmp_path, capsys):
    out = tmp_path / "ds"
    rc = main(["sim", "render", "--views", "3", "--width", "64", "--height", "48", "--out", str(out)])
    assert rc == 0
    ds = load_dataset(out)
    truth = load_truth(out)
    assert len(ds) == 3 and truth["scene"] == "default" and truth["objects"]
    assert [c["view_index"] for c in truth["cameras"]] == [f.view_index for f in ds.frames]
    for f, c in zip(ds.frames, truth["cameras"]):
        # believed vs true camera pose: off by the simulated cell's hand-eye and encoder errors (mm)
        err_mm = np.linalg.norm(f.base_T_cam[:3, 3] - c["base_T_cam"][:3, 3]) * 1000
        assert 0.2 < err_mm < 10.0
        depth, mask = read_truth_view(out, f.view_index)
        assert depth.shape == (48, 64) and mask.shape == (48, 64)
    meta = json.loads((out / "transforms.json").read_text())["fitngp"]
    assert len(meta["tcp_T_cam"]) == 4
    assert "plan: 3 views" in capsys.readouterr().out
    assert main(["sim", "scenes"]) == 0
    assert "default" in capsys.readouterr().out.split()


def test_views_option_and_driver_choices():
    import pytest

    from fitngp.cell.drivers import SimGripper
    from fitngp.cell.scan.viewpoints import select_viewpoints
    from fitngp.cli.sim import scan_overrides
    from fitngp.errors import InputError

    cfg = Config()
    for n in (5, 78, 100):
        scan = with_overrides(cfg, scan=scan_overrides(cfg.scan, n)).scan
        assert len(select_viewpoints(scan)) == n and scan.min_views <= n
    with pytest.raises(InputError):
        scan_overrides(cfg.scan, 0)
    with pytest.raises(InputError, match="share one simulated world"):
        build_drivers(with_overrides(cfg, camera={"driver": "oak"}))
    arm, camera, gripper = build_drivers(with_overrides(cfg, gripper={"driver": "sim"}))
    assert arm.world is camera.world and isinstance(gripper, SimGripper)
    assert build_drivers(cfg)[2] is None
