"""``bench/pose_job.py``: the copy of a scan whose believed camera poses are the TRUE ones, and the
arm-error config it runs by default."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location("pose_job", ROOT / "bench" / "pose_job.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_true_pose_copy_has_the_truths_cameras_and_the_same_images(tmp_path):
    from fitngp.dataset import cam_to_gl, gl_to_cam
    from fitngp.geometry import look_at

    src = tmp_path / "scan"
    (src / "images").mkdir(parents=True)
    (src / "images" / "0000.png").write_bytes(b"png")
    rng = np.random.default_rng(0)
    true = [look_at(np.array([0.45, 0.0, 0.0]) + rng.normal(0, 0.1, 3) + [0, 0, 0.3], np.array([0.45, 0.0, 0.0]))
            for _ in range(3)]
    believed = [T.copy() for T in true]
    for T in believed:
        T[:3, 3] += [0.0015, -0.001, 0.0005]
    # view indices out of order: the copy must pair each frame with its own view's truth
    order = [2, 0, 1]
    frames = [{"file_path": "images/0000.png", "transform_matrix": cam_to_gl(believed[v]).tolist(),
               "fitngp": {"view_index": v}} for v in order]
    (src / "transforms.json").write_text(json.dumps({"frames": frames, "fl_x": 500.0}))
    (src / "truth.json").write_text(json.dumps({"cameras": [{"view_index": v, "base_T_cam": true[v].tolist()}
                                                            for v in range(3)], "objects": []}))
    dst = tmp_path / "true"
    _bench().true_pose_dataset(src, dst)
    doc = json.loads((dst / "transforms.json").read_text())
    assert doc["fl_x"] == 500.0 and len(doc["frames"]) == 3
    for fr, v in zip(doc["frames"], order):
        assert np.allclose(gl_to_cam(np.asarray(fr["transform_matrix"])), true[v], atol=1e-12)
    assert (dst / "images" / "0000.png").read_bytes() == b"png" and (dst / "truth.json").is_file()
    # the source is untouched
    assert np.allclose(gl_to_cam(np.asarray(json.loads((src / "transforms.json").read_text())["frames"][0]
                                            ["transform_matrix"])), believed[2])


def test_the_arm_error_config_puts_a_real_arms_error_on_the_default_scene():
    from fitngp.config import load_config

    cfg = load_config(ROOT / "config" / "arm_error.yaml")
    assert cfg.sim.arm_errors.enabled and cfg.field.per_frame_lr_scale == 1.0
    assert len(cfg.field.pose_align_at) == 4 and cfg.field.pose_align_iterations == 200
    # the default cell keeps its numbers: nothing of this file is on config/sim.yaml
    assert not load_config(ROOT / "config" / "sim.yaml").sim.arm_errors.enabled
