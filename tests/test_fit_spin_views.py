"""The spin read from the captured views (fitting/spin_views.py): rendered views of the default
scene's parts, a fit that starts with the spin and the position off, and the cases where the
views do not show the spin."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fitngp.fitting.catalogue import load_catalogue
from fitngp.fitting.config import FitConfig
from fitngp.fitting.spin_views import PosedViews, refine_spin_views
from fitngp.fitting.symmetry import _rot_z
from fitngp.geometry import look_at
from fitngp.sim.render import Renderer
from fitngp.sim.scene import load_scene
from fitngp.sim.world import sim_intrinsics

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scene():
    return load_scene("default")


@pytest.fixture(scope="module")
def models(scene):
    return {m.name: m for m in load_catalogue(ROOT / "config" / "objects" / "m8.yaml").models}


@pytest.fixture(scope="module")
def views(scene):
    """22 views of the default scene from a scan-like hemisphere (0.3 m, elevations 42° and 58°)."""
    K = sim_intrinsics(640, 480)
    centre = np.array([scene.centre[0], scene.centre[1], scene.table_z])
    poses = []
    for elev, n in ((42.0, 14), (58.0, 8)):
        for az in np.linspace(0.0, 360.0, n, endpoint=False) + 7.0:
            e, a = np.radians(elev), np.radians(az)
            eye = centre + 0.3 * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
            poses.append(look_at(eye, centre))
    r = Renderer(scene)
    rng = np.random.default_rng(3)
    images = [r.render(P, K, rng).rgb for P in poses]
    return PosedViews(np.stack(poses), [K] * len(poses), lambda i: images[i])


def _start(obj, spin_deg: float, offset_m) -> np.ndarray:
    T = obj.base_T_obj.copy()
    T[:3, :3] = T[:3, :3] @ _rot_z(np.radians(spin_deg))
    T[:3, 3] += np.asarray(offset_m)
    return T


def _others(scene, models, name):
    return [(models[o.model].mesh, o.base_T_obj) for o in scene.objects if o.name != name]


@pytest.mark.parametrize("name,spin_deg", [("m8x25_socket_screw_1", 12.0), ("m8x25_socket_screw_1", -17.0),
                                           ("m8x30_hex_bolt_1", -8.0)])
def test_spin_is_read_from_the_views(scene, models, views, name, spin_deg):
    obj = next(o for o in scene.objects if o.name == name)
    m = models[obj.model]
    # the fit's position is off too (0.6 mm, ~1 px): the per-view shift must absorb it
    T0 = _start(obj, spin_deg, [0.0004, -0.0003, 0.0003])
    assert m.symmetry.rotation_error_deg(T0[:3, :3], obj.base_T_obj[:3, :3]) > abs(spin_deg) - 0.1
    T, turn, info = refine_spin_views(views, m, T0, FitConfig(), _others(scene, models, name))
    assert turn is not None, info
    assert info["views"] >= 3
    assert m.symmetry.rotation_error_deg(T[:3, :3], obj.base_T_obj[:3, :3]) < 2.0
    # only the spin turns: the position and the axis are kept
    assert np.allclose(T[:3, 3], T0[:3, 3]) and np.allclose(T[:3, 2], T0[:3, 2], atol=1e-9)


def test_views_without_the_spin_leave_the_pose_alone(scene, models, views):
    obj = next(o for o in scene.objects if o.name == "m8x25_socket_screw_1")
    m = models[obj.model]
    T0 = _start(obj, 10.0, [0.0, 0.0, 0.0])
    cfg = FitConfig()
    # sensor noise instead of the scene: no spin is better than another
    rng = np.random.default_rng(0)
    noise = [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(len(views))]
    noisy = PosedViews(views.poses, views.intrinsics, lambda i: noise[i])
    T, turn, info = refine_spin_views(noisy, m, T0, cfg)
    assert turn is None and np.array_equal(T, T0), info
    # too few views see the socket
    two = PosedViews(views.poses[:2], views.intrinsics[:2], views.load)
    T, turn, info = refine_spin_views(two, m, T0, cfg)
    assert turn is None and np.array_equal(T, T0) and info["views"] < cfg.spin_views_min


def test_a_washer_has_no_spin(views):
    import trimesh

    from fitngp.fitting.models import model_from_mesh

    washer = model_from_mesh(trimesh.creation.annulus(0.0042, 0.008, 0.0016), "washer", "revolution_flip")
    T0 = np.eye(4)
    T0[:3, 3] = [0.45, 0.0, 0.0008]
    T, turn, info = refine_spin_views(views, washer, T0, FitConfig())
    assert turn is None and np.array_equal(T, T0)


def test_images_that_do_not_match_their_intrinsics_are_skipped(scene, models, views):
    obj = next(o for o in scene.objects if o.name == "m8x25_socket_screw_1")
    T0 = _start(obj, 10.0, [0.0, 0.0, 0.0])
    small = PosedViews(views.poses, views.intrinsics, lambda i: np.zeros((240, 320, 3), np.uint8))
    T, turn, info = refine_spin_views(small, models[obj.model], T0, FitConfig())
    assert turn is None and np.array_equal(T, T0) and info["views"] == 0
