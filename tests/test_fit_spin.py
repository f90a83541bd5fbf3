"""The spin refinement (fitting/spin.py): a part's turn about its symmetry axis, read from the
surface that sees it, and left alone where the field does not show that surface."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fitngp.fitting.catalogue import load_catalogue
from fitngp.fitting.config import FitConfig
from fitngp.fitting.ideal import IdealDensity
from fitngp.fitting.spin import refine_spin, spin_points
from fitngp.geometry import make_T
from fitngp.sim.parts import _centre, _cylinder, _union

torch.set_num_threads(1)  # see test_fit_core.py
ROOT = Path(__file__).resolve().parents[1]


def _rz(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def models():
    return {m.name: m for m in load_catalogue(ROOT / "config" / "objects" / "m8.yaml").models}


# a standing socket screw and a bolt lying on the table, axis tilted like the sim scenes'
POSES = {"m8x25_socket_screw": make_T(_rz(37.0) @ np.diag([1.0, -1.0, -1.0]), [0.45, 0.01, 0.0165]),
         "m8x25_hex_bolt": make_T(np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]) @ _rz(11.0),
                                  [0.40, -0.03, 0.0065])}


@pytest.mark.parametrize("name", ["m8x25_socket_screw", "m8x25_hex_bolt"])
@pytest.mark.parametrize("start_deg", [-9.0, 4.0])
def test_spin_is_recovered_from_a_wrong_start(models, name, start_deg):
    m = models[name]
    T_true = POSES[name]
    ideal = IdealDensity([m.mesh], [T_true])
    T0 = T_true.copy()
    T0[:3, :3] = T_true[:3, :3] @ _rz(start_deg)
    assert m.symmetry.rotation_error_deg(T0[:3, :3], T_true[:3, :3]) > 3.5
    T, turn = refine_spin(ideal, m, T0, FitConfig(), floor_z=0.0006)
    assert turn is not None
    assert m.symmetry.rotation_error_deg(T[:3, :3], T_true[:3, :3]) < 0.5
    # the rest of the pose is kept: the axis and the position do not move
    assert np.allclose(T[:3, 3], T0[:3, 3]) and np.allclose(T[:3, 2], T0[:3, 2], atol=1e-9)


def test_sensitive_points_are_the_socket_walls(models):
    P, N = spin_points(models["m8x25_socket_screw"], FitConfig())
    # the head is a body of revolution: only the 6 mm hex socket's walls see the spin
    assert len(P) > 200
    assert np.all(np.abs(N[:, 2]) < 1e-6)
    assert np.all(np.hypot(P[:, 0], P[:, 1]) < 3.47e-3)


def test_unresolved_socket_leaves_the_spin_alone(models):
    """A field whose socket is full (the trained field's fog, at its worst) cannot say the spin."""
    m = models["m8x25_socket_screw"]
    z = m.mesh.bounds
    solid = _centre(_union(_cylinder(6.5, 25.0, 33.0), _cylinder(4.0, 0.0, 25.0)))  # mm, no socket
    solid.apply_scale(1e-3)
    assert np.allclose(solid.bounds, z, atol=1e-4)
    T0 = POSES["m8x25_socket_screw"]
    T, turn = refine_spin(IdealDensity([solid], [T0]), m, T0 @ make_T(_rz(7.0), [0, 0, 0]), FitConfig(),
                          floor_z=0.0006)
    assert turn is None
    assert np.allclose(T, T0 @ make_T(_rz(7.0), [0, 0, 0]))


def test_continuous_symmetry_has_no_spin():
    import trimesh

    from fitngp.fitting.models import model_from_mesh

    washer = model_from_mesh(trimesh.creation.annulus(0.0042, 0.008, 0.0016), "washer", "revolution_flip")
    T0 = make_T(np.eye(3), [0.4, 0.0, 0.0008])
    T, turn = refine_spin(IdealDensity([washer.mesh], [T0]), washer, T0, FitConfig())
    assert turn is None and np.allclose(T, T0)
