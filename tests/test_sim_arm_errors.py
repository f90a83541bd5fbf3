"""A real arm's pose error in the simulated cell (sim.arm_errors)."""

import numpy as np

from fitngp.config import load_config, with_overrides
from fitngp.sim.world import SimWorld, pose_error


def _world(**over):
    cfg = load_config("config/sim.yaml")
    if over:
        cfg = with_overrides(cfg, sim=over)
    return cfg, SimWorld(cfg.sim, cfg.arm, cfg.camera)


def _joints(n=24, seed=0):
    rng = np.random.default_rng(seed)
    home = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])
    return [home + rng.uniform(-0.4, 0.4, 6) for _ in range(n)]


def test_off_by_default_and_the_default_cell_unchanged():
    cfg, w = _world()
    assert not cfg.sim.arm_errors.enabled
    for q in _joints(4):
        # encoder offsets and the hand-eye error only, as before; no vibration at a capture
        assert np.allclose(w.true_base_T_cam(q), w.true_kin.fk(q) @ w.truth.tcp_T_cam_true)
        assert np.allclose(w.true_base_T_cam(q, capture=3), w.true_base_T_cam(q))


def test_realistic_errors_size_common_and_random_parts():
    _cfg, w = _world(errors={"hand_eye_translation_mm": 0.9, "hand_eye_rotation_deg": 0.32},
                     arm_errors={"enabled": True})
    qs = _joints(40)
    e = np.array([[*pose_error(w.believed_base_T_cam(q), w.true_base_T_cam(q, capture=i)).values()]
                  for i, q in enumerate(qs)])
    rms = np.sqrt((e ** 2).mean(axis=0))
    assert 0.9 < rms[0] < 2.5 and 0.2 < rms[1] < 0.7, rms
    # the random part: the same joints at two captures differ; the common part repeats
    q = qs[0]
    a, b = w.true_base_T_cam(q, capture=0), w.true_base_T_cam(q, capture=1)
    assert 1e-5 < np.linalg.norm(a[:3, 3] - b[:3, 3]) < 3e-3
    assert np.allclose(w.true_base_T_cam(q, capture=0), a)


def test_camera_reports_each_frames_error():
    from fitngp.sim.camera import SimCamera
    from fitngp.sim.scene import random_scene

    cfg, w = _world(arm_errors={"enabled": True})
    cfg = with_overrides(cfg, camera={"width": 64, "height": 48})
    w = SimWorld(cfg.sim, cfg.arm, cfg.camera, scene=random_scene({"m8_nut": 1}, seed=0))
    cam = SimCamera(w)
    cam.connect()
    cam.capture()
    cam.capture()
    errs = w.truth.as_dict()["frame_errors"]
    assert [e["capture"] for e in errs] == [0, 1] and all(e["translation_mm"] > 0 for e in errs)
