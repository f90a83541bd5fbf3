"""Procedural parts: ISO dimensions to 0.01 mm, watertight, canonical frame, declared symmetry."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from fitngp.errors import InputError
from fitngp.sim import parts

TOL = 0.01  # mm


def _r(v: np.ndarray) -> np.ndarray:
    return np.hypot(v[:, 0], v[:, 1])


@pytest.fixture(scope="module")
def meshes() -> dict[str, trimesh.Trimesh]:
    return {n: parts.build_part(n) for n in parts.PART_NAMES}


def test_every_part_is_watertight_centred_and_declares_its_symmetry(meshes):
    assert set(parts.PART_NAMES) == {"m8_nut", "m8x25_hex_bolt", "m8x30_hex_bolt", "m8x25_socket_screw",
                                     "m8_washer", "box", "can"}
    assert parts.SYMMETRY == {"m8_nut": "dihedral:6", "m8x25_hex_bolt": "cyclic:6", "m8x30_hex_bolt": "cyclic:6",
                              "m8x25_socket_screw": "cyclic:6", "m8_washer": "revolution_flip",
                              "box": "dihedral:2", "can": "revolution_flip"}
    for name, m in meshes.items():
        assert m.is_watertight and m.is_winding_consistent, name
        assert m.volume > 0, name
        np.testing.assert_allclose(m.bounds.mean(axis=0), 0.0, atol=1e-9, err_msg=name)


def test_nut_iso_4032(meshes):
    m = meshes["m8_nut"]
    ex = m.extents
    assert abs(ex[1] - 13.0) < TOL          # across flats (flats face ±y)
    assert abs(ex[0] - 14.38) < TOL         # across (rounded) corners
    assert abs(ex[2] - 6.8) < TOL
    r = _r(m.vertices)
    inner = r[r < 5.0]
    assert len(inner) and np.all(np.abs(inner - 6.647 / 2) < TOL)   # hole = M8 minor diameter
    hexa = 2 * np.sqrt(3) * 6.5 ** 2
    hole = np.pi * (6.647 / 2) ** 2
    assert 0.97 * (hexa - hole) * 6.8 < m.volume < (hexa - hole) * 6.8


@pytest.mark.parametrize("name,length", [("m8x25_hex_bolt", 25.0), ("m8x30_hex_bolt", 30.0)])
def test_hex_bolts_iso_4017(meshes, name, length):
    m = meshes[name]
    v = m.vertices
    top = v[:, 2].max()
    assert abs(m.extents[2] - (length + 5.3)) < TOL
    head = v[_r(v) > 4.5]
    assert abs(head[:, 2].min() - (top - 5.3)) < TOL       # head height, head at +z
    assert abs(np.ptp(head[:, 1]) - 13.0) < TOL and abs(np.ptp(head[:, 0]) - 14.38) < TOL
    shank = v[v[:, 2] < top - 5.3 - 0.01]
    assert np.all(np.abs(_r(shank) - 4.0) < TOL)            # Ø8 shank
    assert abs((top - 5.3) - v[:, 2].min() - length) < TOL  # nominal length under the head
    expect = 2 * np.sqrt(3) * 6.5 ** 2 * 5.3 + np.pi * 16 * length
    assert 0.97 * expect < m.volume < expect


def test_socket_screw_iso_4762(meshes):
    m = meshes["m8x25_socket_screw"]
    v = m.vertices
    top = v[:, 2].max()
    assert abs(m.extents[2] - 33.0) < TOL
    assert abs(_r(v).max() - 6.5) < TOL                      # Ø13 head
    head_side = v[np.abs(_r(v) - 6.5) < 1e-6]
    assert abs(np.ptp(head_side[:, 2]) - 8.0) < TOL          # 8 high
    socket = v[(_r(v) < 3.9) & (v[:, 2] > top - 8.0 + 0.01)]
    assert abs(socket[:, 2].min() - (top - 4.0)) < TOL       # 4 deep
    assert abs(_r(socket).max() - 6.0 / np.sqrt(3)) < TOL    # 6 AF hex: corners at 3.464
    shank = v[v[:, 2] < top - 8.0 - 0.01]
    assert np.all(np.abs(_r(shank) - 4.0) < TOL)
    hexa = 2 * np.sqrt(3) * 3.0 ** 2
    expect = np.pi * 6.5 ** 2 * 8 - hexa * 4 + np.pi * 16 * 25
    assert 0.98 * expect < m.volume < 1.0 * expect


def test_washer_box_can(meshes):
    w = meshes["m8_washer"]
    r = _r(w.vertices)
    assert abs(r.min() - 4.2) < TOL and abs(r.max() - 8.0) < TOL and abs(w.extents[2] - 1.6) < TOL
    assert 0.98 * np.pi * (64 - 4.2 ** 2) * 1.6 < w.volume < np.pi * (64 - 4.2 ** 2) * 1.6
    np.testing.assert_allclose(meshes["box"].extents, [70, 100, 40], atol=TOL)
    assert abs(meshes["box"].volume - 70 * 100 * 40) < 1e-6
    c = meshes["can"]
    np.testing.assert_allclose(c.extents, [73, 73, 105], atol=TOL)


@pytest.mark.parametrize("name", ["m8_nut", "m8x25_hex_bolt", "m8x25_socket_screw", "m8_washer", "box"])
def test_declared_symmetry_maps_the_mesh_onto_itself(meshes, name):
    m = meshes[name]
    kind, _, n = parts.SYMMETRY[name].partition(":")
    n = int(n) if n else 6  # revolution: check 6 sample angles (the circles have 72 facets)
    rots = [Rotation.from_euler("z", 360.0 / n, degrees=True)]
    if kind in ("dihedral", "revolution_flip"):
        rots.append(Rotation.from_euler("x", 180, degrees=True))
    tree = cKDTree(m.vertices)
    for R in rots:
        d, _ = tree.query(R.apply(m.vertices))
        assert d.max() < 1e-6, (name, R.as_rotvec())


def test_shipped_meshes_match_the_generator(meshes):
    for name, m in meshes.items():
        shipped = trimesh.load(parts.MESH_DIR / f"{name}.ply", process=False)
        assert len(shipped.faces) == len(m.faces), name
        np.testing.assert_allclose(shipped.vertices, m.vertices, atol=1e-5, err_msg="regenerate: "
                                   "python -m fitngp.sim.parts")
        np.testing.assert_array_equal(shipped.faces, m.faces)


def test_part_mesh_is_metres():
    m = parts.part_mesh("m8_nut")
    assert abs(m.extents[2] - 0.0068) < 1e-8


def test_load_mesh_units_and_bad_files(tmp_path):
    p = tmp_path / "cube.stl"
    trimesh.creation.box((10, 20, 30)).export(p)
    m = parts.load_mesh(p, "mm")
    np.testing.assert_allclose(m.extents, [0.01, 0.02, 0.03])
    with pytest.raises(InputError, match="missing.ply.*not found"):
        parts.load_mesh(tmp_path / "missing.ply")
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 9\nend_header\n\x00\x01")
    with pytest.raises(InputError, match="bad.ply"):
        parts.load_mesh(bad)
    with pytest.raises(InputError, match="units"):
        parts.load_mesh(p, "inch")
    with pytest.raises(InputError, match="unknown part"):
        parts.build_part("m9_nut")
