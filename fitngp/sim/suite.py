"""The realistic suite's parts, distractors and scenes (``fitngp bench realistic``).

Part families far beyond the paper's M8 set, 5 mm to 15 cm, procedural (shapely extrusions,
manifold3d booleans), millimetres:

| family | models | symmetry | material |
| --- | --- | --- | --- |
| fasteners | ``m3_nut``, ``m12_nut`` (ISO 4032), ``m6x20_hex_bolt`` (ISO 4017),
  ``m5x16_socket_screw`` (ISO 4762, black oxide) | dihedral:6 / cyclic:6 | zinc-plated steel |
| washers | ``m6_washer``, ``m10_washer`` (ISO 7089) | revolution_flip | steel |
| brackets | ``l_bracket_alu`` (machined angle, holes, a slot, one gusset), ``motor_mount_printed``
  (plate with an off-centre boss and a rib), ``gripper_finger_printed`` (a tapered finger with a
  pad), ``base_plate_alu`` (150 × 80 × 8 plate, pocket, holes, a notch) | none | aluminium / dark plastic |
| thin | ``shim_plate`` (54 × 34 × 1 steel shim, slot and hole on its long axis: the same turned
  over about that axis), ``z_bracket_sheet`` (1.5 mm bent sheet) | cyclic:2 about the long axis /
  none | steel / aluminium |
| turned | ``alu_spacer`` (Ø10 × 20, bore 5.3), ``pulley_alu`` (hub, teeth, one flange),
  ``knob_plastic`` (five-lobed knob) | revolution_flip / revolution / cyclic:5 | aluminium / dark plastic |

Each model is BUILT in a canonical frame (axis z, bounding-box centre at the origin) and WRITTEN
in a "CAD" frame of its own (:data:`CAD_FRAMES`: the origin 15-90 mm off the part, the symmetry
axis tilted away from z), as a customer's export would be. The catalogue
(``config/realistic/catalogue.yaml``) says only what a user knows: file, units, symmetry, the
symmetry axis in the file's frame, count. ``python -m fitngp.sim.suite`` rewrites the meshes,
the catalogue and the scene files under ``config/realistic/`` (deterministic).

Distractors (in no catalogue): a cable, a tape roll, a hex key, a small cardboard box, a zip tie.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from fitngp.sim.parts import _circle, _cylinder, _difference, _extrude, _hexagon, _union

SUITE_DIR = Path(__file__).resolve().parents[2] / "config" / "realistic"

# name: (family, symmetry, material, colour (linear RGB))
STEEL = (0.62, 0.63, 0.66)
ALU = (0.86, 0.87, 0.89)
DARK = (0.035, 0.035, 0.04)
MODELS: dict[str, tuple[str, str, str, tuple[float, float, float]]] = {
    "m3_nut": ("fasteners", "dihedral:6", "steel", STEEL),
    "m12_nut": ("fasteners", "dihedral:6", "steel", STEEL),
    "m6x20_hex_bolt": ("fasteners", "cyclic:6", "steel", STEEL),
    "m5x16_socket_screw": ("fasteners", "cyclic:6", "steel", (0.10, 0.10, 0.11)),  # black oxide
    "m6_washer": ("washers", "revolution_flip", "steel", STEEL),
    "m10_washer": ("washers", "revolution_flip", "steel", STEEL),
    "l_bracket_alu": ("brackets", "none", "aluminium", ALU),
    "motor_mount_printed": ("brackets", "none", "plastic", DARK),
    "gripper_finger_printed": ("brackets", "none", "plastic", (0.05, 0.06, 0.08)),
    "base_plate_alu": ("brackets", "none", "aluminium", ALU),
    # the slot and the hole lie on the plate's long axis: turned over about that axis it is the same
    # plate (a half-turn, cyclic:2 about canonical x, not z: SYMMETRY_AXES)
    "shim_plate": ("thin", "cyclic:2", "steel", (0.7, 0.7, 0.72)),
    "z_bracket_sheet": ("thin", "none", "aluminium", (0.8, 0.8, 0.82)),
    "alu_spacer": ("turned", "revolution_flip", "aluminium", ALU),
    "pulley_alu": ("turned", "revolution", "aluminium", ALU),
    "knob_plastic": ("turned", "cyclic:5", "plastic", DARK),
}
FAMILIES = tuple(dict.fromkeys(v[0] for v in MODELS.values()))
SYMMETRY_AXES: dict[str, tuple[float, float, float]] = {"shim_plate": (1.0, 0.0, 0.0)}
"""The symmetry axis in the canonical frame where it is not z (the catalogue gives it in the file's)."""

DISTRACTORS: dict[str, tuple[str, tuple[float, float, float]]] = {
    "cable": ("plastic", (0.02, 0.02, 0.025)),
    "tape_roll": ("plastic", (0.75, 0.68, 0.45)),
    "hex_key": ("steel", (0.2, 0.2, 0.22)),
    "small_box": ("matte", (0.60, 0.42, 0.24)),
    "zip_tie": ("plastic", (0.85, 0.85, 0.8)),
}


def _poly_box(x0, y0, x1, y1):
    from shapely.geometry import box

    return box(x0, y0, x1, y1)


def _hole(poly, x, y, d):
    from shapely.affinity import translate

    return poly.difference(translate(_circle(d / 2, 48), x, y))


def _nut(af, ac, h, hole):
    return _extrude(_hexagon(af, ac).difference(_circle(hole / 2)), h)


def _bolt(af, ac, head_h, d, length):
    return _union(_extrude(_hexagon(af, ac), head_h, 0.0), _cylinder(d / 2, -length, 1e-3))


def _rotate_x(m: trimesh.Trimesh, deg: float) -> trimesh.Trimesh:
    m.apply_transform(trimesh.transformations.rotation_matrix(np.radians(deg), [1, 0, 0]))
    return m


def build_model(name: str) -> trimesh.Trimesh:
    """The suite model ``name`` in mm, canonical frame (symmetry axis z, bounding-box centre at 0)."""
    from shapely.affinity import translate
    from shapely.geometry import Polygon

    if name == "m3_nut":
        m = _nut(5.5, 6.01, 2.4, 2.459)
    elif name == "m12_nut":
        m = _nut(18.0, 19.85, 10.8, 10.106)
    elif name == "m6x20_hex_bolt":
        m = _bolt(10.0, 10.89, 4.0, 6.0, 20.0)
    elif name == "m5x16_socket_screw":
        head = _cylinder(4.25, 0.0, 5.0)
        socket = _extrude(_hexagon(4.0), 4.0, 2.0)
        m = _union(_difference(head, socket), _cylinder(2.5, -16.0, 1e-3))
    elif name == "m6_washer":
        m = _extrude(_circle(6.0).difference(_circle(3.2)), 1.6)
    elif name == "m10_washer":
        m = _extrude(_circle(10.0).difference(_circle(5.25)), 2.0)
    elif name == "l_bracket_alu":
        base = _hole(_hole(_poly_box(0, 0, 40, 25), 10, 12.5, 5.5), 30, 12.5, 5.5)
        m = _extrude(base, 3.0)
        wall = _poly_box(0, 0, 40, 30)
        slot = _poly_box(14, 12, 30, 17.5).buffer(2.7)
        wall = wall.difference(slot)
        w = _extrude(wall, 3.0)
        w = _rotate_x(w, 90)  # wall in the xz plane, thickness along −y … +0
        w.apply_translation([0, 3.0, 0])
        m = _union(m, w)
        # a chamfer-like gusset on one side only: no mirror symmetry
        gusset = _extrude(Polygon([(0, 0), (12, 0), (0, 12)]), 3.0)
        gusset = _rotate_x(gusset, 90)
        gusset.apply_transform(trimesh.transformations.rotation_matrix(np.radians(-90), [0, 0, 1]))
        gusset.apply_translation([3.0, 3.0 + 12, 0])
        m = _union(m, gusset)
    elif name == "motor_mount_printed":
        plate = _poly_box(0, 0, 60, 45)
        for x, y in ((8, 8), (52, 8), (8, 37)):
            plate = _hole(plate, x, y, 3.4)
        plate = _hole(plate, 34, 24, 22.0)
        m = _extrude(plate, 5.0)
        boss = _extrude(_circle(14.0, 64).difference(_circle(11.0, 64)), 9.0, 4.99)
        boss.apply_translation([34, 24, 0])
        m = _union(m, boss)
        rib = _extrude(_poly_box(0, 40, 20, 45), 14.0, 4.99)
        m = _union(m, rib)
    elif name == "gripper_finger_printed":
        prof = Polygon([(0, 0), (70, 3), (70, 11), (0, 18)])
        prof = _hole(_hole(prof, 8, 9, 4.4), 20, 9, 4.4)
        m = _extrude(prof, 10.0)
        pad = _extrude(_poly_box(48, -2.0, 68, 3.5), 10.0)
        m = _union(m, pad)
    elif name == "base_plate_alu":
        plate = _poly_box(0, 0, 150, 80)
        for x, y in ((10, 10), (140, 10), (10, 70), (140, 70), (60, 40)):
            plate = _hole(plate, x, y, 6.6)
        m = _extrude(plate, 8.0)
        pocket = _extrude(_poly_box(85, 20, 130, 60).buffer(4.0), 5.0, 4.0)
        m = _difference(m, pocket)
        notch = _extrude(_poly_box(-1, 30, 12, 50), 10.0, -1.0)
        m = _difference(m, notch)
    elif name == "shim_plate":
        plate = _poly_box(0, 0, 50, 30).buffer(2.0).difference(
            translate(_poly_box(10, 13, 30, 17), 0, 0).buffer(0.5))
        plate = _hole(plate, 40, 15, 8.0)
        m = _extrude(plate, 1.0)
    elif name == "z_bracket_sheet":
        t = 1.5
        prof = Polygon([(0, 0), (20, 0), (20, 15), (40, 15), (40, 15 + t), (20 - t, 15 + t), (20 - t, t), (0, t)])
        m = _extrude(prof, 18.0)
        m = _rotate_x(m, 90)
        # a mounting hole in the lower flange only (it breaks the bent sheet's point symmetry)
        m = _difference(m, _cylinder(2.2, -1.0, 3.0))
    elif name == "alu_spacer":
        m = _extrude(_circle(5.0).difference(_circle(2.65)), 20.0)
    elif name == "pulley_alu":
        hub = _cylinder(8.0, 0.0, 16.0)
        flange = _cylinder(11.0, 0.0, 1.5)
        teeth = _cylinder(6.4, 1.49, 8.0)
        m = _union(_union(hub, flange), teeth)
        m = _difference(m, _cylinder(2.5, -1, 17))
        # a grub screw hole breaks the revolution only a little: kept out, so "revolution" holds
    elif name == "knob_plastic":
        from shapely.ops import unary_union

        lobes = [translate(_circle(5.5, 48), 9.0 * np.cos(a), 9.0 * np.sin(a)) for a in np.arange(5) * 2 * np.pi / 5]
        body = unary_union([_circle(10.0, 90), *lobes])
        m = _extrude(body, 12.0)
        m = _union(m, _cylinder(5.0, 11.99, 18.0, 60))
        m = _difference(m, _cylinder(2.0, -1, 10))
    else:
        raise KeyError(f"unknown suite model {name!r}; the models are {', '.join(MODELS)}")
    return _centred(m)


def _centred(m: trimesh.Trimesh) -> trimesh.Trimesh:
    """``m`` moved so that its bounding box is centred on the origin, its vertices merged and its
    normals made consistent (in place; returned)."""
    m.apply_translation(-m.bounds.mean(axis=0))
    m.merge_vertices()
    m.fix_normals()
    return m


def build_distractor(name: str) -> trimesh.Trimesh:
    """A distractor in mm, resting frame (lowest point z = 0 not needed: the scene places it)."""
    from shapely.geometry import LineString

    if name == "cable":
        t = np.linspace(0, 1, 80)
        wave = 18 * np.sin(2 * np.pi * 1.3 * t) + 8 * np.sin(2 * np.pi * 3.1 * t)
        path = np.c_[-60 + 120 * t, wave, np.full_like(t, 2.5)]
        m = trimesh.creation.sweep_polygon(_circle(2.5, 16), path)
    elif name == "tape_roll":
        m = _extrude(_circle(38.0, 96).difference(_circle(25.0, 96)), 19.0)
    elif name == "hex_key":
        line = LineString([(0, 0), (0, 60), (18, 60)])
        poly = line.buffer(2.0, cap_style=3, join_style=2)
        m = _extrude(poly, 3.5)
    elif name == "small_box":
        m = _extrude(_poly_box(0, 0, 60, 40), 30.0)
    elif name == "zip_tie":
        line = LineString([(0, 0), (90, 5), (150, 0)])
        m = _extrude(line.buffer(2.0), 1.2)
    else:
        raise KeyError(f"unknown distractor {name!r}; the distractors are {', '.join(DISTRACTORS)}")
    return _centred(m)


def cad_frame(name: str) -> np.ndarray:
    """``file_T_canonical`` of ``name`` (mm): where the designer left the part in its file — the
    origin 15-90 mm away and the axes turned (the symmetry axis is never the file's z)."""
    rng = np.random.default_rng(abs(hash_name(name)))
    from scipy.spatial.transform import Rotation

    while True:
        R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        if abs(R[2, 2]) < 0.9:  # the canonical z (symmetry axis) well away from the file's z
            break
    T = np.eye(4)
    T[:3, :3] = R
    d = rng.normal(size=3)
    T[:3, 3] = d / np.linalg.norm(d) * rng.uniform(15, 90)
    return T


def hash_name(name: str) -> int:
    import zlib

    return zlib.crc32(name.encode())


@functools.cache
def model_file_mesh(name: str) -> trimesh.Trimesh:
    """The model as written to its file: mm, in its CAD frame."""
    m = build_model(name)
    m.apply_transform(cad_frame(name))
    return m


#: the suite's scenes: (name, seed, radius m, objects [(model, name or None, touch or None)], distractors)
SCENES: list[tuple[str, int, float, list[tuple[str, str | None, str | None]], list[str]]] = [
    ("r1_fasteners", 101, 0.085,
     [("m3_nut", None, None), ("m12_nut", None, None), ("m6x20_hex_bolt", None, None), ("m6x20_hex_bolt", None, None),
      ("m5x16_socket_screw", None, None), ("m6_washer", None, None), ("m10_washer", None, None),
      ("knob_plastic", None, None)],
     ["cable", "tape_roll"]),
    ("r2_brackets_touching", 102, 0.09,
     [("l_bracket_alu", "bracket", None), ("motor_mount_printed", "mount", None),
      ("gripper_finger_printed", None, None), ("m6x20_hex_bolt", None, "bracket"), ("m10_washer", None, "mount"),
      ("alu_spacer", None, None), ("m12_nut", None, None)],
     ["hex_key", "small_box", "zip_tie"]),
    ("r3_plate_and_thin", 103, 0.1,
     [("base_plate_alu", None, None), ("shim_plate", None, None), ("z_bracket_sheet", None, None),
      ("pulley_alu", None, None), ("m5x16_socket_screw", None, None), ("m3_nut", None, None),
      ("m6_washer", None, None), ("m6_washer", None, None)],
     ["cable", "hex_key"]),
    ("r4_dark_plastic", 104, 0.09,
     [("knob_plastic", None, None), ("knob_plastic", None, None), ("motor_mount_printed", None, None),
      ("gripper_finger_printed", None, None), ("m5x16_socket_screw", None, None),
      ("m5x16_socket_screw", None, None), ("m6x20_hex_bolt", None, None), ("alu_spacer", None, None),
      ("pulley_alu", None, None)],
     ["tape_roll", "zip_tie", "small_box"]),
    ("r5_dense_touching", 105, 0.09,
     [("m12_nut", "nut_a", None), ("m10_washer", None, "nut_a"), ("pulley_alu", "pulley", None),
      ("alu_spacer", None, "pulley"), ("gripper_finger_printed", "finger", None), ("m6x20_hex_bolt", None, "finger"),
      ("m3_nut", None, None), ("m6_washer", None, None), ("knob_plastic", None, None),
      ("m5x16_socket_screw", None, None), ("shim_plate", None, None), ("z_bracket_sheet", None, None)],
     ["cable", "hex_key", "zip_tie", "tape_roll"]),
    ("r6_all_families", 106, 0.095,
     [("l_bracket_alu", None, None), ("m12_nut", None, None), ("m3_nut", None, None), ("m10_washer", None, None),
      ("shim_plate", None, None), ("alu_spacer", None, None), ("knob_plastic", None, None),
      ("motor_mount_printed", None, None), ("m6x20_hex_bolt", None, None), ("pulley_alu", None, None)],
     ["small_box", "cable"]),
]


def write_scenes(out: Path = SUITE_DIR) -> list[Path]:
    """Write the suite's scene files under ``out/scenes/`` (meshes referenced in their CAD frames)."""
    out = Path(out)
    (out / "scenes").mkdir(parents=True, exist_ok=True)
    paths = []
    for name, seed, radius, objects, distractors in SCENES:
        lines = [f"# The realistic suite's scene {name} (generated by `python -m fitngp.sim.suite`): "
                 f"{len(objects)} catalogue parts", "# and " + ", ".join(distractors) + " (in no catalogue) on a "
                 "printed mat on a bench, the robot's base and a wall in view.",
                 f"name: {name}", f"seed: {seed}", f"radius: {radius}", "centre: [0.45, 0.0]", "clearance_mm: 3",
                 "world: {}", "objects:"]
        for model, oname, touch in objects:
            _fam, sym, mat, col = MODELS[model]
            lines += [f"  - model: {model}", f"    mesh: ../meshes/{model}.ply", "    units: mm",
                      "    frame: file", f"    symmetry: {sym}", f"    material: {mat}",
                      f"    colour: [{col[0]}, {col[1]}, {col[2]}]"]
            if oname:
                lines.append(f"    name: {oname}")
            if touch:
                lines.append(f"    touch: {touch}")
        lines.append("distractors:")
        for dname in distractors:
            mat, col = DISTRACTORS[dname]
            lines += [f"  - model: {dname}", f"    mesh: ../distractors/{dname}.ply", "    units: mm",
                      f"    material: {mat}", f"    colour: [{col[0]}, {col[1]}, {col[2]}]"]
        p = out / "scenes" / f"{name}.yaml"
        p.write_text("\n".join(lines) + "\n")
        paths.append(p)
    return paths


def suite_scenes(out: Path = SUITE_DIR) -> list[Path]:
    """The suite's scene files, in order."""
    return [Path(out) / "scenes" / f"{s[0]}.yaml" for s in SCENES]


def family_of(model: str) -> str:
    return MODELS[model][0] if model in MODELS else "other"


def write_suite(out: Path = SUITE_DIR) -> list[Path]:
    """Write the meshes (CAD frames), the distractors and the catalogue under ``out``."""
    import yaml

    out = Path(out)
    (out / "meshes").mkdir(parents=True, exist_ok=True)
    (out / "distractors").mkdir(parents=True, exist_ok=True)
    written = []
    cat = []
    for name, (family, sym, _mat, _col) in MODELS.items():
        p = out / "meshes" / f"{name}.ply"
        p.write_bytes(trimesh.exchange.ply.export_ply(model_file_mesh(name), encoding="binary"))
        written.append(p)
        entry: dict[str, Any] = {"name": name, "mesh": f"meshes/{name}.ply", "units": "mm", "symmetry": sym,
                                 "count": "any"}
        if sym != "none":
            axis = cad_frame(name)[:3, :3] @ np.asarray(SYMMETRY_AXES.get(name, (0.0, 0.0, 1.0)))
            entry["axis"] = [round(float(a), 6) for a in axis]
        cat.append((family, entry))
    for name in DISTRACTORS:
        p = out / "distractors" / f"{name}.ply"
        p.write_bytes(trimesh.exchange.ply.export_ply(build_distractor(name), encoding="binary"))
        written.append(p)
    lines = ["# The realistic suite's catalogue (fitngp bench realistic): what a user knows of each part —",
             "# its file (as the CAD export left it: origin anywhere, axes anywhere), the units, the symmetry",
             "# and, for a symmetric part, its axis in the file's frame; generated by `python -m fitngp.sim.suite`.",
             "objects:"]
    current: str | None = None
    for fam, e in cat:
        if fam != current:
            lines.append(f"  # {fam}")
            current = fam
        lines.append(f"  - name: {e['name']}")
        for k in ("mesh", "units", "symmetry", "axis", "count"):
            if k in e:
                text = yaml.safe_dump(e[k], default_flow_style=True).strip().removesuffix("...").strip()
                lines.append(f"    {k}: {text}")
    cp = out / "catalogue.yaml"
    cp.write_text("\n".join(lines) + "\n")
    written.append(cp)
    return written + write_scenes(out)


if __name__ == "__main__":
    for p in write_suite():
        print(p)
