"""The physically based render path (Mitsuba): camera convention against the ray caster, output."""

import numpy as np
import pytest

from fitngp.sim.config import RenderConfig
from fitngp.sim.render import Renderer
from fitngp.sim.scene import World, random_scene
from fitngp.sim.truth import hemisphere_look_at_poses
from fitngp.sim.world import sim_intrinsics


def _coverage_raycast(scene, T, K, factor=4):
    """Per-object pixel coverage (n, H, W) from the ray caster's mask at ``factor``× resolution."""
    big = Renderer(scene, RenderConfig(supersample=1, shadows=False)).render(T, K.scaled(K.width * factor,
                                                                                            K.height * factor)).mask
    n = len(scene.objects)
    cov = np.stack([(big == i + 1).reshape(K.height, factor, K.width, factor).mean(axis=(1, 3)) for i in range(n)])
    return cov


def _centroid(c):
    yy, xx = np.mgrid[0:c.shape[0], 0:c.shape[1]]
    return np.array([(c * xx).sum(), (c * yy).sum()]) / c.sum()


@pytest.mark.parametrize("dist", [(0.0, 0.0, 0.0, 0.0, 0.0), (-0.1, 0.04, 0.0008, -0.0006, 0.0)])
def test_silhouettes_agree_with_the_ray_caster(dist):
    from fitngp.sim.pbr import PbrRenderer

    # parts well apart, so that each silhouette's centroid is its own
    scene = random_scene({"m8x30_hex_bolt": 2, "m8_nut": 1}, seed=3, radius=0.05, clearance_mm=25)
    K = sim_intrinsics(160, 120, dist=dist)
    pr = PbrRenderer(scene, RenderConfig(engine="pbr", pbr_threads=2))
    try:
        for T in hemisphere_look_at_poses(scene.centre3, 0.25, 6, seed=2)[::3]:
            cov_pbr = pr.silhouette_coverage(T, K, spp=64)
            cov_rc = _coverage_raycast(scene, T, K)
            import cv2

            for c in cov_rc:
                if c.sum() < 20:
                    continue
                near = cv2.dilate((c > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
                mine = np.where(near, cov_pbr, 0.0)
                d = np.linalg.norm(_centroid(mine) - _centroid(c))
                assert d < 0.5, f"silhouette centroids {d:.2f} px apart"
                # the boundary: the area agrees to within half a pixel along the outline
                outline = max(1.0, float(np.count_nonzero(near & ~(cv2.erode((c > 0.5).astype(np.uint8),
                                                                               np.ones((3, 3), np.uint8)) > 0))) / 2)
                assert abs(mine.sum() - c.sum()) / outline < 0.5
    finally:
        pr.close()


def test_pbr_render_output_and_sensor_variation():
    from fitngp.sim.pbr import PbrRenderer

    scene = random_scene({"m8_nut": 2, "m8_washer": 1}, seed=1, radius=0.04)
    scene.world = World()
    K = sim_intrinsics(96, 72)
    pr = PbrRenderer(scene, RenderConfig(engine="pbr", pbr_spp=4, pbr_threads=2))
    T = hemisphere_look_at_poses(scene.centre3, 0.3, 4, seed=0)[1]
    a = pr.render(T, K, np.random.default_rng(0))
    b = pr.render(T, K, np.random.default_rng(1))
    pr.close()
    assert a.rgb.shape == (72, 96, 3) and a.rgb.dtype == np.uint8
    assert a.mask.max() >= 1 and np.isfinite(a.depth[a.mask > 0]).all()
    assert 40 < a.rgb.mean() < 230
    assert np.abs(a.rgb.astype(float) - b.rgb).mean() > 1.0  # per-image exposure, white balance, noise


def test_denoised_low_sample_renders_are_closer_to_the_converged_image():
    """The denoiser removes the path tracer's speckle (which a camera does not have) without
    moving the picture: a denoised 16-sample render is as near a 512-sample reference as the raw
    one would be at many times the samples, and the mat's print survives (most of the reference's
    edge energy is still there; 4 samples keep about half of it)."""
    from fitngp.sim.pbr import PbrRenderer

    scene = random_scene({"m8_nut": 1, "m8x30_hex_bolt": 1}, seed=2, radius=0.04)
    scene.world = World()
    K = sim_intrinsics(128, 96)
    T = hemisphere_look_at_poses(scene.centre3, 0.3, 4, seed=0)[1]
    raw = PbrRenderer(scene, RenderConfig(engine="pbr", pbr_threads=2, pbr_denoise=False))
    den = PbrRenderer(scene, RenderConfig(engine="pbr", pbr_threads=2, pbr_denoise=True))
    try:
        ref = raw.render_linear(T, K, spp=512, seed=7)
        noisy = raw.render_linear(T, K, spp=16, seed=1)
        clean = den.render_linear(T, K, spp=16, seed=1)
    finally:
        raw.close()
        den.close()
    err_noisy = float(np.sqrt(np.mean((noisy - ref) ** 2)))
    err_clean = float(np.sqrt(np.mean((clean - ref) ** 2)))
    assert err_clean < 0.4 * err_noisy, (err_clean, err_noisy)
    assert abs(float(clean.mean()) - float(ref.mean())) < 0.02 * float(ref.mean()) + 1e-3  # no shift in brightness
    # detail kept: the reference's gradient energy is mostly still there
    def grad(x):
        g = x.mean(2)
        return np.abs(np.diff(g, axis=0)).mean() + np.abs(np.diff(g, axis=1)).mean()
    assert grad(clean) > 0.65 * grad(ref)


def test_a_printed_board_renders_where_it_lies_and_is_detected():
    """The calibration board (a textured patch) in the physically based render: detected, not
    mirrored, and PnP puts it where the scene has it (so a realistic cell can be calibrated)."""
    from fitngp.calibration.detect import detect_board, solve_view_pose
    from fitngp.cell.calibrate import board_pose, calibration_scene
    from fitngp.config import load_config
    from fitngp.sim.pbr import PbrRenderer

    cfg = load_config("config/realistic/cell.yaml")
    scene = calibration_scene(cfg)
    patch = scene.patches[0]
    B = patch.base_T_patch
    w, h = patch.size_m
    centre = B[:3, 3] + B[:3, 0] * w / 2 + B[:3, 1] * h / 2
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ np.array([[0.96, -0.28, 0], [0.28, 0.96, 0], [0, 0, 1.0]])
    T[:3, 3] = centre + [0.01, -0.02, 0.32]
    K = sim_intrinsics(320, 240)
    pr = PbrRenderer(scene, RenderConfig(engine="pbr", pbr_threads=2, pbr_spp=4))
    try:
        img = pr.render(T, K, np.random.default_rng(0)).rgb
    finally:
        pr.close()
    det = detect_board(img, cfg.board)
    assert det.n_corners >= 12, det.n_corners
    cam_T_board, rms = solve_view_pose(det, K)
    assert rms < 1.0
    # the board's frame as the calibration knows it, seen from this camera
    truth = np.linalg.inv(T) @ board_pose(cfg)
    assert np.linalg.norm(cam_T_board[:3, 3] - truth[:3, 3]) * 1000 < 1.5
    cos = (np.trace(cam_T_board[:3, :3].T @ truth[:3, :3]) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 1.0
