"""Renderer against analytic truth: depth of a plane and a sphere to 0.1 mm, masks against projected
geometry, OpenCV distortion round trips to 0.05 px, anti-aliasing, glints, shadows, noise."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from fitngp.camera import Intrinsics
from fitngp.geometry import look_at
from fitngp.sim.config import RenderConfig
from fitngp.sim.parts import part_mesh
from fitngp.sim.render import Renderer, pixel_rays
from fitngp.sim.scene import Scene, SceneObject, TexturedPatch, resting_pose
from fitngp.sim.world import sim_intrinsics

CENTRE = np.array([0.45, 0.0, 0.0])
DIST = (-0.12, 0.05, 0.001, -0.0008, -0.01)
R_BALL = 0.02
QUIET = RenderConfig(noise_std=0.0)


def _ball_scene(material="matte", table_z=0.0) -> Scene:
    T = np.eye(4)
    T[:3, 3] = CENTRE + [0.0, 0.0, table_z + R_BALL]
    ball = SceneObject("ball", "sphere", T, "revolution_flip", trimesh.creation.icosphere(5, R_BALL),
                       material, (0.6, 0.6, 0.6))
    return Scene("ball", [ball], table_z, (0.45, 0.0))


def _cv_rays(K: Intrinsics, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Ray directions (x, y, 1) from OpenCV's own iterative undistortion (independent of the renderer)."""
    pts = np.c_[u, v].astype(np.float64).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    xy = cv2.undistortPoints(pts, K.K, np.array(K.dist), criteria=crit).reshape(-1, 2)
    return np.c_[xy, np.ones(len(xy))]


def _pix(K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    v, u = np.mgrid[0:K.height, 0:K.width]
    return u.ravel().astype(float), v.ravel().astype(float)


def test_distortion_round_trips_through_opencv():
    K = sim_intrinsics(640, 480, dist=DIST)
    rng = np.random.default_rng(0)
    u, v = rng.uniform(0, 639, 2000), rng.uniform(0, 479, 2000)
    rays = pixel_rays(u, v, K)
    back, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K.K, np.array(DIST))
    assert np.abs(back.reshape(-1, 2) - np.c_[u, v]).max() < 0.05
    cv = _cv_rays(K, u, v)
    assert np.abs((cv[:, :2] - rays[:, :2]) * K.fx).max() < 0.05


def test_plane_depth_matches_analytic_with_distortion():
    K = sim_intrinsics(320, 240, dist=DIST)
    scene = Scene("empty", [], 0.013, (0.45, 0.0))
    T = look_at(CENTRE + [-0.15, 0.12, 0.3], CENTRE)
    out = Renderer(scene, QUIET).render(T, K)
    u, v = _pix(K)
    d = _cv_rays(K, u, v) @ T[:3, :3].T
    depth = (0.013 - T[2, 3]) / d[:, 2]
    np.testing.assert_array_less(np.abs(out.depth.ravel() - depth), 1e-4)
    assert np.all(out.mask == 0)
    np.testing.assert_allclose(out.normals.reshape(-1, 3), np.tile([0, 0, 1.0], (K.width * K.height, 1)))


def test_sphere_depth_and_mask_match_analytic():
    K = sim_intrinsics(320, 240)
    scene = _ball_scene()
    T = look_at(CENTRE + [0.12, -0.1, 0.22], CENTRE + [0, 0, R_BALL])
    out = Renderer(scene, QUIET).render(T, K)
    u, v = _pix(K)
    d = _cv_rays(K, u, v) @ T[:3, :3].T
    oc = T[:3, 3] - (CENTRE + [0, 0, R_BALL])
    a = np.einsum("ij,ij->i", d, d)
    b = 2 * d @ oc
    c = oc @ oc - R_BALL ** 2
    disc = b * b - 4 * a * c
    analytic = (disc > 0).reshape(K.height, K.width)
    s = (-b - np.sqrt(np.clip(disc, 0, None))) / (2 * a)
    rendered = out.mask == 1
    both = (analytic & rendered).ravel()
    assert both.sum() > 1000
    # 0.1 mm, away from the silhouette (where a ray grazes the tessellated sphere)
    inner = cv2.erode(analytic.astype(np.uint8), np.ones((3, 3), np.uint8)).ravel() > 0
    assert np.abs(out.depth.ravel()[inner] - s[inner]).max() < 1e-4
    # the mask differs only on the silhouette's boundary pixels
    a8 = analytic.astype(np.uint8)
    ring = cv2.dilate(a8, np.ones((3, 3), np.uint8)) - cv2.erode(a8, np.ones((3, 3), np.uint8))
    diff = analytic ^ rendered
    assert np.all(ring[diff] == 1)
    assert diff.sum() < 0.05 * ring.sum()
    # normals: outward from the centre
    P = T[:3, 3] + s[both, None] * d[both]
    n_true = (P - (CENTRE + [0, 0, R_BALL])) / R_BALL
    cosang = np.einsum("ij,ij->i", n_true, out.normals.reshape(-1, 3)[both])
    assert cosang.min() > 0.995


def test_part_mask_matches_projected_mesh():
    K = sim_intrinsics(320, 240)
    mesh = part_mesh("m8x25_hex_bolt")
    from fitngp.sim.scene import rest_rotations

    Rs, _ = rest_rotations("m8x25_hex_bolt", mesh)
    T_obj = resting_pose(mesh, Rs[0], (0.45, 0.0), 0.4, 0.0)
    scene = Scene("bolt", [SceneObject("bolt", "m8x25_hex_bolt", T_obj, "cyclic:6", mesh)], 0.0, (0.45, 0.0))
    T = look_at(CENTRE + [0.03, 0.05, 0.12], CENTRE)
    out = Renderer(scene, QUIET).render(T, K)
    cam_T_obj = np.linalg.inv(T) @ T_obj
    pc = mesh.vertices @ cam_T_obj[:3, :3].T + cam_T_obj[:3, 3]
    uv = pc[:, :2] / pc[:, 2:] * [K.fx, K.fy] + [K.cx, K.cy]
    # exact reference: pixel centres inside any projected triangle
    u0, v0 = np.floor(uv.min(axis=0)).astype(int)
    u1, v1 = np.ceil(uv.max(axis=0)).astype(int)
    vv, uu = np.mgrid[v0:v1 + 1, u0:u1 + 1]
    q = np.c_[uu.ravel(), vv.ravel()].astype(float)
    a, b, c = uv[mesh.faces[:, 0]], uv[mesh.faces[:, 1]], uv[mesh.faces[:, 2]]

    def side(p0, p1):
        return ((p1[:, 0] - p0[:, 0])[None] * (q[:, 1:2] - p0[:, 1][None])
                - (p1[:, 1] - p0[:, 1])[None] * (q[:, 0:1] - p0[:, 0][None]))

    s1, s2, s3 = side(a, b), side(b, c), side(c, a)
    inside = ((s1 >= 0) & (s2 >= 0) & (s3 >= 0)) | ((s1 <= 0) & (s2 <= 0) & (s3 <= 0))
    ref = np.zeros((K.height, K.width), bool)
    ref[v0:v1 + 1, u0:u1 + 1] = inside.any(axis=1).reshape(uu.shape)
    rendered = out.mask == 1
    assert ref.sum() > 800
    diff = ref ^ rendered
    assert diff.sum() <= 2, np.argwhere(diff)
    # truth normals are the hit faces' normals: unit, facing the camera, one of the mesh's
    v, u = np.nonzero(rendered)
    rays = pixel_rays(u.astype(float), v.astype(float), K) @ T[:3, :3].T
    n = out.normals[v, u]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    assert np.all(np.einsum("ij,ij->i", n, rays) < 0)
    face_n = mesh.face_normals @ T_obj[:3, :3].T
    assert np.all((n @ face_n.T).max(axis=1) > 1 - 1e-5)


def test_board_corners_land_where_opencv_projects_them():
    """A printed checkerboard patch rendered through the distorted lens: OpenCV finds its corners
    where cv2.projectPoints puts them (so calibration sees the true lens model)."""
    K = sim_intrinsics(640, 480, dist=DIST)
    sq, nx, ny, margin = 0.01, 9, 7, 1
    px_per_sq = 40
    img = np.full(((ny + 2 * margin) * px_per_sq, (nx + 2 * margin) * px_per_sq), 255, np.uint8)
    for j in range(ny):
        for i in range(nx):
            if (i + j) % 2 == 0:
                y0, x0 = (j + margin) * px_per_sq, (i + margin) * px_per_sq
                img[y0:y0 + px_per_sq, x0:x0 + px_per_sq] = 0
    size = ((nx + 2 * margin) * sq, (ny + 2 * margin) * sq)
    base_T_board = np.eye(4)
    base_T_board[:3, :3] = np.diag([1.0, -1.0, -1.0])   # face up: x along +x, rows along −y, z down
    base_T_board[:3, 3] = [0.45 - size[0] / 2, size[1] / 2, 0.0005]
    patch = TexturedPatch(np.dstack([img] * 3), size, base_T_board)
    scene = Scene("board", [], 0.0, (0.45, 0.0), patches=[patch])
    T = look_at([0.45 - 0.08, -0.06, 0.2], [0.45, 0.0, 0.0])
    out = Renderer(scene, QUIET).render(T, K)
    gray = cv2.cvtColor(out.rgb, cv2.COLOR_RGB2GRAY)
    found, corners = cv2.findChessboardCorners(gray, (nx - 1, ny - 1))
    assert found
    corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)).reshape(-1, 2)
    ix, iy = np.meshgrid(np.arange(1, nx), np.arange(1, ny))
    obj = np.c_[(ix.ravel() + margin) * sq, (iy.ravel() + margin) * sq, np.zeros(ix.size)]
    pts = obj @ base_T_board[:3, :3].T + base_T_board[:3, 3]
    cam_T_base = np.linalg.inv(T)
    pc = pts @ cam_T_base[:3, :3].T + cam_T_base[:3, 3]
    proj, _ = cv2.projectPoints(pc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K.K, np.array(DIST))
    proj = proj.reshape(-1, 2)
    # OpenCV may order the corners from either end
    err = np.linalg.norm(corners[:, None] - proj[None], axis=2).min(axis=1)
    assert np.median(err) < 0.05 and err.max() < 0.15, err


def test_table_texture_is_antialiased_consistently_across_resolutions():
    """The 1 mm grid filtered over the pixel footprint: a 160×120 view equals a 640×480 view of
    the same camera box-downsampled 4×, so views at different distances agree (no aliasing)."""
    K = sim_intrinsics(640, 480)
    k4 = K.scaled(160, 120)
    scene = Scene("empty", [], 0.0, (0.45, 0.0))
    T = look_at(CENTRE + [-0.2, 0.1, 0.35], CENTRE)
    r = Renderer(scene, QUIET)
    fine = r.render(T, K).linear
    coarse = r.render(T, k4).linear
    down = cv2.resize(fine, (160, 120), interpolation=cv2.INTER_AREA)
    err = np.abs(down - coarse)
    point_sampled = np.abs(fine[1::4, 1::4] - coarse)  # what one ray per pixel would give: aliasing
    assert err.mean() < 0.012 and np.percentile(err, 99) < 0.07
    assert err.mean() < 0.3 * point_sampled.mean()
    # and the grid is there: plenty of contrast at full resolution
    assert fine[..., 1].std() > 0.03


def test_objects_are_antialiased_by_supersampling():
    K = sim_intrinsics(640, 480)
    scene = _ball_scene("metal")
    T = look_at(CENTRE + [0.1, 0.05, 0.25], CENTRE)
    fine = Renderer(scene, RenderConfig(noise_std=0.0, supersample=1)).render(T, K).linear
    coarse = Renderer(scene, RenderConfig(noise_std=0.0, supersample=4)).render(T, K.scaled(160, 120))
    down = cv2.resize(fine, (160, 120), interpolation=cv2.INTER_AREA)
    edge = cv2.dilate((coarse.mask > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert np.abs(down - coarse.linear)[edge].mean() < 0.03


def _top_pixel_colour(scene, eye, K):
    top = CENTRE + [0, 0, 2 * R_BALL]
    T = look_at(eye, top)
    out = Renderer(scene, QUIET).render(T, K)
    cam = np.linalg.inv(T)
    p = cam[:3, :3] @ top + cam[:3, 3]
    u, v = K.fx * p[0] / p[2] + K.cx, K.fy * p[1] / p[2] + K.cy
    return out.linear[int(round(v)), int(round(u))]


def test_metal_glints_and_matte_is_lambertian():
    K = sim_intrinsics(320, 240)
    eyes = [CENTRE + [0.2, -0.15, 0.3], CENTRE + [-0.25, 0.2, 0.15]]
    matte = [_top_pixel_colour(_ball_scene("matte"), e, K) for e in eyes]
    metal = [_top_pixel_colour(_ball_scene("metal"), e, K) for e in eyes]
    assert np.abs(matte[0] - matte[1]).max() < 0.02
    assert np.abs(metal[0] - metal[1]).max() > 0.1


def test_shadows_darken_the_table_behind_the_object():
    K = sim_intrinsics(320, 240)
    scene = _ball_scene()
    T = look_at(CENTRE + [0.0, 0.0, 0.35], CENTRE, up_hint=(1, 0, 0))
    lit = Renderer(scene, RenderConfig(noise_std=0.0, shadows=False)).render(T, K)
    shaded = Renderer(scene, RenderConfig(noise_std=0.0, shadows=True)).render(T, K)
    table = lit.mask == 0
    ratio = shaded.linear[..., 1][table] / np.maximum(lit.linear[..., 1][table], 1e-6)
    assert (ratio < 0.6).sum() > 200          # a real shadow on the table ...
    assert np.median(ratio) > 0.999           # ... and the rest of the table untouched


def test_sensor_noise_has_the_configured_std():
    K = sim_intrinsics(160, 120)
    scene = Scene("empty", [], 0.0, (0.45, 0.0))
    T = look_at(CENTRE + [0.0, 0.1, 0.3], CENTRE)
    r = Renderer(scene, RenderConfig(noise_std=0.02))
    clean = r.render(T, K).rgb.astype(float)
    noisy = r.render(T, K, np.random.default_rng(1)).rgb.astype(float)
    assert abs((noisy - clean).std() / 255.0 - 0.02) < 0.004
    again = r.render(T, K, np.random.default_rng(1)).rgb
    np.testing.assert_array_equal(again, noisy)


def test_bad_inputs():
    K = sim_intrinsics(64, 48)
    r = Renderer(Scene("empty", [], 0.0, (0.45, 0.0)))
    with pytest.raises(ValueError, match="4×4"):
        r.render(np.eye(3), K)
    from fitngp.errors import InputError

    with pytest.raises(InputError, match="uint8 RGB"):
        Renderer(Scene("b", [], 0.0, patches=[TexturedPatch(np.zeros((4, 4)), (0.1, 0.1), np.eye(4))]))
