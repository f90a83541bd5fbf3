"""Procedural, watertight meshes of the paper's parts, with ISO dimensions, in millimetres.

Canonical frame (docs/dev/CONTRACTS.md): the symmetry axis is the model's z, the origin is the
centre of the axis-aligned bounding box. Hex heads and nuts have a pair of corners on ±x, so
their flats face ±y (13 mm across flats along y). Bolts and screws have their head at +z.

| model | dimensions (mm) | symmetry |
| --- | --- | --- |
| ``m8_nut`` (ISO 4032) | 13 AF, corners rounded to 14.38 (e_min), 6.8 high, 6.647 hole (M8 minor D1) | dihedral:6 |
| ``m8x25_hex_bolt`` / ``m8x30_hex_bolt`` (ISO 4017) | head 13 AF × 5.3, e 14.38; shank Ø8 × 25 / 30 | cyclic:6 |
| ``m8x25_socket_screw`` (ISO 4762) | head Ø13 × 8 with a 6 AF socket 4 deep; shank Ø8 × 25 | cyclic:6 |
| ``m8_washer`` (ISO 7089) | Ø8.4 / Ø16 × 1.6 | revolution_flip |
| ``box`` | 70 × 100 × 40 (x × y × z) | dihedral:2 |
| ``can`` | a 400 g food can: Ø73 × 105 | revolution_flip |

Threads are not modelled (a radiance field at ~1 mm cannot see them). ``python -m
fitngp.sim.parts`` regenerates ``config/meshes/*.ply``; a test checks the shipped files match.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import trimesh

from fitngp.errors import InputError
from fitngp.resources import config_dir

# ISO dimensions, mm
M8_AF = 13.0            # across flats of nut and bolt head
M8_AC = 14.38           # across corners (ISO 4032 / 4017 e_min): the corners are rounded to this
NUT_HEIGHT = 6.8
NUT_HOLE = 6.647        # M8x1.25 internal minor diameter D1
BOLT_HEAD_HEIGHT = 5.3
SHANK_D = 8.0
SOCKET_HEAD_D = 13.0
SOCKET_HEAD_H = 8.0
SOCKET_AF = 6.0
SOCKET_DEPTH = 4.0      # ISO 4762 t_min for M8
WASHER_ID, WASHER_OD, WASHER_T = 8.4, 16.0, 1.6
BOX_SIZE = (70.0, 100.0, 40.0)
CAN_D, CAN_H = 73.0, 105.0

SEGMENTS = 72           # facets on a circle: a multiple of 6 so the 6-fold symmetry is exact; vertices lie on it

SYMMETRY: dict[str, str] = {
    "m8_nut": "dihedral:6",
    "m8x25_hex_bolt": "cyclic:6",
    "m8x30_hex_bolt": "cyclic:6",
    "m8x25_socket_screw": "cyclic:6",
    "m8_washer": "revolution_flip",
    "box": "dihedral:2",
    "can": "revolution_flip",
}
PART_NAMES: tuple[str, ...] = tuple(SYMMETRY)
#: The default material of each part: zinc-plated steel glints, the box is cardboard.
MATERIAL: dict[str, str] = {name: "metal" for name in PART_NAMES} | {"box": "matte"}

MESH_DIR = config_dir() / "meshes"


def _circle(r: float, n: int = SEGMENTS):
    from shapely.geometry import Polygon

    a = np.arange(n) * 2 * np.pi / n
    return Polygon(np.c_[r * np.cos(a), r * np.sin(a)])


def _hexagon(af: float, corner_d: float | None = None, rotate: float = 0.0):
    """A regular hexagon with ``af`` across flats, corners on ±x, optionally rounded to ``corner_d``."""
    from shapely.geometry import Polygon

    rc = af / np.sqrt(3.0)
    a = np.arange(6) * np.pi / 3 + rotate
    hexa = Polygon(np.c_[rc * np.cos(a), rc * np.sin(a)])
    if corner_d is not None:
        hexa = hexa.intersection(_circle(corner_d / 2.0, 4 * SEGMENTS))
    return hexa


def _extrude(poly, height: float, z0: float = 0.0) -> trimesh.Trimesh:
    m = trimesh.creation.extrude_polygon(poly, height)
    m.apply_translation([0, 0, z0])
    return m


def _cylinder(r: float, z0: float, z1: float, n: int = SEGMENTS) -> trimesh.Trimesh:
    return _extrude(_circle(r, n), z1 - z0, z0)


def _union(a: trimesh.Trimesh, b: trimesh.Trimesh) -> trimesh.Trimesh:
    return trimesh.boolean.union([a, b], engine="manifold")


def _difference(a: trimesh.Trimesh, b: trimesh.Trimesh) -> trimesh.Trimesh:
    return trimesh.boolean.difference([a, b], engine="manifold")


def _centre(m: trimesh.Trimesh) -> trimesh.Trimesh:
    m.apply_translation(-m.bounds.mean(axis=0))
    m.merge_vertices()
    m.fix_normals()
    return m


def _hex_bolt(length: float) -> trimesh.Trimesh:
    head = _extrude(_hexagon(M8_AF, M8_AC), BOLT_HEAD_HEIGHT, 0.0)
    shank = _cylinder(SHANK_D / 2, -length, 1e-3)  # overlaps the head by 1 µm so the union is clean
    return _union(head, shank)


def build_part(name: str) -> trimesh.Trimesh:
    """The procedural mesh of ``name`` (one of :data:`PART_NAMES`), millimetres, canonical frame."""
    from shapely.geometry import box as sbox

    if name == "m8_nut":
        ring = _hexagon(M8_AF, M8_AC).difference(_circle(NUT_HOLE / 2))
        m = _extrude(ring, NUT_HEIGHT)
    elif name == "m8x25_hex_bolt":
        m = _hex_bolt(25.0)
    elif name == "m8x30_hex_bolt":
        m = _hex_bolt(30.0)
    elif name == "m8x25_socket_screw":
        head = _cylinder(SOCKET_HEAD_D / 2, 0.0, SOCKET_HEAD_H)
        socket = _extrude(_hexagon(SOCKET_AF), SOCKET_DEPTH + 1.0, SOCKET_HEAD_H - SOCKET_DEPTH)
        shank = _cylinder(SHANK_D / 2, -25.0, 1e-3)
        m = _union(_difference(head, socket), shank)
    elif name == "m8_washer":
        m = _extrude(_circle(WASHER_OD / 2).difference(_circle(WASHER_ID / 2)), WASHER_T)
    elif name == "box":
        x, y, z = BOX_SIZE
        m = _extrude(sbox(-x / 2, -y / 2, x / 2, y / 2), z)
    elif name == "can":
        m = _cylinder(CAN_D / 2, 0.0, CAN_H, 4 * SEGMENTS)
    else:
        raise InputError(f"unknown part {name!r}; the procedural parts are: {', '.join(PART_NAMES)}")
    return _centre(m)


def load_mesh(path: str | Path, units: str = "mm") -> trimesh.Trimesh:
    """Any mesh file trimesh reads, converted to METRES. ``units``: 'mm', 'cm' or 'm'.

    Raises :class:`InputError` naming the file when it is missing, unreadable or empty.
    """
    scale = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}.get(units)
    if scale is None:
        raise InputError(f"{path}: units {units!r} not understood; use 'mm', 'cm' or 'm'")
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: mesh file not found")
    try:
        m = trimesh.load(path, force="mesh", process=True)
    except Exception as e:  # trimesh raises many kinds for a bad file
        raise InputError(f"{path}: not a mesh trimesh can read ({type(e).__name__}: {e})") from None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise InputError(f"{path}: holds no triangles")
    m = m.copy()
    m.apply_scale(scale)
    return m


@functools.cache
def _part_m(name: str) -> trimesh.Trimesh:
    m = build_part(name)
    m.apply_scale(1e-3)
    return m


def part_mesh(name: str) -> trimesh.Trimesh:
    """The procedural part ``name`` in METRES (a copy; cached build)."""
    return _part_m(name).copy()


def write_meshes(out_dir: str | Path = MESH_DIR) -> list[Path]:
    """Write every part to ``out_dir/NAME.ply`` (binary, millimetres)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name in PART_NAMES:
        p = out_dir / f"{name}.ply"
        p.write_bytes(trimesh.exchange.ply.export_ply(build_part(name), encoding="binary"))
        paths.append(p)
    return paths


if __name__ == "__main__":
    for p in write_meshes():
        print(p)
