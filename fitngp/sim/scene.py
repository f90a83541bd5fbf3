"""Simulated scenes: a table with printed graph paper, parts at stable resting poses, lights.

A :class:`Scene` is plain data: the table plane ``z = table_z`` (base frame, metres) covered by a
sheet of graph paper (1 mm grid, bolder 10 mm lines, printed labels and marks so that every
patch is unambiguous), object instances with their TRUE poses, lights, and optionally textured
planar patches (a ChArUco board image supplied by the caller: this module knows nothing of
calibration).

Scenes come from a seed (:func:`random_scene`), from a YAML scene file (:func:`load_scene_file`)
or by name from the built-in set in ``fitngp/sim/scenes/`` (:func:`load_scene`):
``default`` (5 M8 parts), ``m8_1`` … ``m8_4`` (the paper's quantitative set, 43 instances of
nuts, M8x25 and M8x30 hex bolts and M8x25 socket screws), ``mixed`` (washers, a box, a can,
bolts). A scene file (all keys optional except where said)::

    name: my_scene
    table_z: 0.0                 # m, the table plane in the base frame
    centre: [0.45, 0.0]          # m, the scan centre on the table
    radius: 0.06                 # m, random placements stay within this distance of the centre
    seed: 0                      # seed of every random choice (positions, yaw, resting face)
    clearance_mm: 3              # minimum gap between footprints
    paper_size: [0.6, 0.6]       # m, the graph paper sheet (centred on the centre)
    random: {m8_nut: 2, m8x25_hex_bolt: 1}   # this many instances of each part, placed at random
    objects:                     # explicit instances, placed before the random ones
      - model: m8_nut            # a part name (fitngp.sim.parts.PART_NAMES) ...
        name: nut_a              # default: model_N
        xy: [0.45, 0.01]         # m; default random
        yaw_deg: 30              # default random
        rest: 0                  # resting pose, 0 = most likely (flat); default random by likelihood
        material: metal          # metal | matte (default: the part's)
        colour: [0.7, 0.7, 0.72] # linear RGB albedo 0..1
      - model: my_bracket        # ... or any mesh with its units and symmetry
        mesh: meshes/bracket.stl # relative to the scene file
        units: mm
        symmetry: none
    lights:                      # default: one key light (casts soft shadows) and a fill light
      - position: [0.6, -0.3, 0.9]
        intensity: 2.2
        radius: 0.05             # m, the light's size (penumbra)
        shadows: true

Every object rests ON the table (its lowest point at ``table_z``), on one of its stable faces
(trimesh's quasi-static stable poses: standing, flat, on its side), with non-overlapping
footprints.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from fitngp.errors import InputError
from fitngp.sim import parts

SCENE_DIR = Path(__file__).resolve().parent / "scenes"
SYMMETRIES = ("none", "revolution", "revolution_flip")  # plus cyclic:N and dihedral:N
METAL_COLOUR = (0.62, 0.63, 0.66)
DEFAULT_COLOURS: dict[str, tuple[float, float, float]] = {
    "box": (0.60, 0.42, 0.24),   # cardboard
    "can": (0.72, 0.72, 0.74),   # tinplate
}


def check_symmetry(sym: str, where: str = "symmetry") -> str:
    """Validate a symmetry name of docs/dev/CONTRACTS.md; return it."""
    if sym in SYMMETRIES:
        return sym
    kind, _, n = str(sym).partition(":")
    if kind in ("cyclic", "dihedral") and n.isdigit() and int(n) >= 1:
        return sym
    raise InputError(f"{where}: {sym!r} is not a symmetry; use none, cyclic:N, dihedral:N, revolution "
                     "or revolution_flip")


@dataclass
class SceneObject:
    """One object instance. ``base_T_obj`` maps the model's coordinates (metres) into the base frame."""

    name: str
    model: str
    base_T_obj: np.ndarray
    symmetry: str
    mesh: trimesh.Trimesh = field(repr=False)  # model frame, metres
    material: str = "metal"  # "metal" (glints) or "matte"
    colour: tuple[float, float, float] = METAL_COLOUR

    def world_mesh(self) -> trimesh.Trimesh:
        m = self.mesh.copy()
        m.apply_transform(self.base_T_obj)
        return m

    def as_truth(self) -> dict[str, Any]:
        return {"name": self.name, "model": self.model, "base_T_obj": np.asarray(self.base_T_obj).tolist(),
                "symmetry": self.symmetry, "material": self.material}


@dataclass
class Light:
    """A spherical light: ``position`` (base frame, m), ``intensity`` (irradiance on a facing surface,
    relative), ``radius`` (m, sets the penumbra), ``shadows`` (cast shadow rays)."""

    position: tuple[float, float, float]
    intensity: float = 1.0
    radius: float = 0.05
    shadows: bool = True


@dataclass
class TexturedPatch:
    """A printed planar rectangle (e.g. a ChArUco board) supplied by the caller.

    ``image``: (H, W, 3) uint8 RGB; ``size_m``: (width, height) of the WHOLE image in metres;
    ``base_T_patch``: the patch frame in the base frame — origin at the image's top-left corner,
    x along the image's columns, y along its rows (so z = x × y points into the print; a patch
    lying face-up on the table has z pointing down). The print is visible from both sides.
    """

    image: np.ndarray
    size_m: tuple[float, float]
    base_T_patch: np.ndarray
    name: str = "board"


@dataclass(frozen=True)
class Paper:
    """The graph paper sheet on the table: axis-aligned, centred at ``centre`` (m), ``size`` (m)."""

    centre: tuple[float, float] = (0.45, 0.0)
    size: tuple[float, float] = (0.6, 0.6)
    seed: int = 0


@dataclass
class World:
    """What a real cell has beyond the mat (drawn by the physically based renderer only; the ray
    caster keeps its endless table): the mat (the graph paper sheet, ``mat_thickness`` thick) lies on
    a bench top ``bench`` = [xmin, ymin, xmax, ymax] (base frame, m) of ``bench_height`` over the
    floor, the robot's base at the origin, a wall facing the robot at ``wall_x`` (None: no wall)
    and box-shaped fixtures ``(centre xy, size xyz, colour)`` standing on the bench."""

    bench: tuple[float, float, float, float] = (-0.35, -0.6, 1.05, 0.6)
    bench_height: float = 0.8
    mat_thickness: float = 0.002
    robot_base: bool = True
    wall_x: float | None = 1.05
    wall_colour: tuple[float, float, float] = (0.55, 0.56, 0.52)
    fixtures: list = field(default_factory=lambda: [((0.78, 0.38), (0.16, 0.10, 0.12), (0.12, 0.16, 0.35)),
                                                    ((0.70, -0.40), (0.22, 0.12, 0.06), (0.30, 0.30, 0.32))])


@dataclass
class Scene:
    """A table top with objects, lights and optional textured patches (see the module doc).

    ``distractors``: things on the mat that are not in any catalogue (a cable, a tape roll, a
    tool): rendered and listed in the truth apart from ``objects``. ``world``: the bench, the
    robot's base and the wall around the mat (:class:`World`; None: the ray caster's endless table).
    """

    name: str
    objects: list[SceneObject]
    table_z: float = 0.0
    centre: tuple[float, float] = (0.45, 0.0)
    lights: list[Light] = field(default_factory=list)
    paper: Paper = field(default_factory=Paper)
    patches: list[TexturedPatch] = field(default_factory=list)
    seed: int | None = None
    distractors: list[SceneObject] = field(default_factory=list)
    world: World | None = None

    def __post_init__(self) -> None:
        if not self.lights:
            self.lights = default_lights(self.centre, self.table_z)

    @property
    def centre3(self) -> np.ndarray:
        return np.array([self.centre[0], self.centre[1], self.table_z])

    def object(self, name: str) -> SceneObject:
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(name)

    def with_patch(self, patch: TexturedPatch) -> Scene:
        """A copy of the scene with ``patch`` added (e.g. a calibration board)."""
        return Scene(self.name, list(self.objects), self.table_z, self.centre, list(self.lights), self.paper,
                     [*self.patches, patch], self.seed, list(self.distractors), self.world)

    def as_truth(self) -> dict[str, Any]:
        """The scene part of truth.json (docs/dev/CONTRACTS.md)."""
        d = {"scene": self.name, "objects": [o.as_truth() for o in self.objects], "table_z": self.table_z,
             "centre": list(self.centre), "seed": self.seed}
        if self.distractors:
            d["distractors"] = [o.as_truth() for o in self.distractors]
        return d


def default_lights(centre: tuple[float, float], table_z: float) -> list[Light]:
    cx, cy = centre
    return [Light((cx + 0.35, cy - 0.25, table_z + 0.9), 2.3, 0.06, True),   # key light, soft shadows
            Light((cx - 0.5, cy + 0.4, table_z + 0.7), 0.6, 0.2, False)]     # fill light


# ---------------------------------------------------------------------------------------------
# resting poses and placement


def _stable(m: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Stable resting rotations, most likely first, in an order that does not depend on the CPU.

    A part that rolls (a screw on its side) has dozens of resting faces of equal likelihood;
    trimesh returns them in the convex hull's facet order with likelihoods equal only to the last
    bits, and both differ between CPUs (an Intel and an AMD machine put 3 socket screws and 2 bolts
    of the benchmark scenes on other faces). So likelihoods are rounded to 1e-6 and ties are broken
    by the rotation itself (its entries rounded to 1e-6, lexicographically)."""
    T, p = m.compute_stable_poses(n_samples=1, sigma=0.0)
    R = np.asarray([np.asarray(t)[:3, :3] for t in T])
    p = np.round(np.asarray(p, float), 6)
    keys = np.round(R.reshape(len(R), 9), 6) + 0.0  # + 0.0: -0.0 and 0.0 sort alike
    order = np.lexsort(tuple(keys[:, j] for j in range(8, -1, -1)) + (-p,))
    R, p = R[order], p[order]
    return R, p / p.sum()


@functools.cache
def _part_rest_poses(model: str) -> tuple[np.ndarray, np.ndarray]:
    return _stable(parts.part_mesh(model))


_MESH_RESTS: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def rest_rotations(model: str, mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """(K, 3, 3) rotations that put ``mesh`` on a stable face, and their likelihoods (sum 1, descending)."""
    if model in parts.PART_NAMES:
        return _part_rest_poses(model)
    key = (model, len(mesh.vertices), float(np.round(np.asarray(mesh.vertices).sum(), 9)))
    if key not in _MESH_RESTS:
        _MESH_RESTS[key] = _stable(mesh)
    return _MESH_RESTS[key]


def resting_pose(mesh: trimesh.Trimesh, R_rest: np.ndarray, xy: tuple[float, float], yaw: float,
                 table_z: float) -> np.ndarray:
    """``base_T_obj`` with the mesh rotated by ``R_rest`` then ``yaw`` about z, its footprint's bbox
    centred at ``xy`` and its lowest point on the table."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R_rest
    v = mesh.vertices @ R.T
    lo, hi = v.min(axis=0), v.max(axis=0)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [xy[0] - (lo[0] + hi[0]) / 2, xy[1] - (lo[1] + hi[1]) / 2, table_z - lo[2]]
    return T


def _footprint(mesh: trimesh.Trimesh, T: np.ndarray):
    from shapely.geometry import MultiPoint

    v = mesh.vertices @ T[:3, :3].T + T[:3, 3]
    return MultiPoint(v[:, :2]).convex_hull


@dataclass
class _Request:
    model: str
    mesh: trimesh.Trimesh
    symmetry: str
    material: str
    colour: tuple[float, float, float]
    name: str | None = None
    xy: tuple[float, float] | None = None
    yaw_deg: float | None = None
    rest: int | None = None
    where: str = ""
    touch: str | None = None  # place it touching this (already placed) object
    distractor: bool = False


def _place(requests: list[_Request], centre: tuple[float, float], radius: float, table_z: float,
           rng: np.random.Generator, clearance: float, where: str) -> list[SceneObject]:
    placed: list[SceneObject] = []
    shapes: list[Any] = []  # the placed footprints (shapely polygons)
    counts: dict[str, int] = {}
    # explicit positions first, then the largest random ones (they are the hardest to fit), the
    # ones that touch another last
    order = sorted(range(len(requests)),
                   key=lambda i: (requests[i].touch is not None, requests[i].xy is None,
                                  -float(np.max(requests[i].mesh.extents))))
    out: list[tuple[int, SceneObject]] = []
    by_name: dict[str, int] = {}
    for i in order:
        r = requests[i]
        Rs, probs = rest_rotations(r.model, r.mesh)
        if r.rest is not None and not 0 <= r.rest < len(Rs):
            raise InputError(f"{r.where}.rest: {r.rest} is out of range; {r.model} has {len(Rs)} resting poses "
                             f"(0 = most likely)")
        if r.touch is not None:
            if r.touch not in by_name:
                raise InputError(f"{r.where}.touch: {r.touch!r} is not the name of another object of the scene")
            T, fp = _touching(r, Rs, probs, shapes[by_name[r.touch]], shapes, by_name[r.touch], table_z, rng,
                              clearance)
            shapes.append(fp)
            if r.name:
                by_name[r.name] = len(shapes) - 1
            out.append((i, SceneObject(r.name or "", r.model, T, r.symmetry, r.mesh, r.material, r.colour)))
            continue
        for _attempt in range(400):
            k = r.rest if r.rest is not None else int(rng.choice(len(Rs), p=probs))
            yaw = np.radians(r.yaw_deg) if r.yaw_deg is not None else rng.uniform(0, 2 * np.pi)
            if r.xy is not None:
                xy = r.xy
            else:
                rad = radius * np.sqrt(rng.uniform())
                ang = rng.uniform(0, 2 * np.pi)
                xy = (centre[0] + rad * np.cos(ang), centre[1] + rad * np.sin(ang))
            T = resting_pose(r.mesh, Rs[k], xy, yaw, table_z)
            fp = _footprint(r.mesh, T)
            if all(fp.distance(s) >= clearance for s in shapes):
                break
            if r.xy is not None:
                raise InputError(f"{r.where}.xy: {r.model} at {list(r.xy)} overlaps another object")
        else:
            raise InputError(f"{where}: could not place {len(requests)} objects without overlap within "
                             f"radius {radius} m; increase 'radius' or place fewer objects")
        shapes.append(fp)
        if r.name:
            by_name[r.name] = len(shapes) - 1
        n = counts.get(r.model, 0) + 1
        counts[r.model] = n
        out.append((i, SceneObject(r.name or "", r.model, T, r.symmetry, r.mesh, r.material, r.colour)))
    out.sort(key=lambda x: x[0])
    # names in request order: model_1, model_2, ...
    counts = {}
    names = set()
    for _i, o in out:
        if not o.name:
            counts[o.model] = counts.get(o.model, 0) + 1
            o.name = f"{o.model}_{counts[o.model]}"
        if o.name in names:
            raise InputError(f"{where}: object name {o.name!r} is used twice")
        names.add(o.name)
        placed.append(o)
    return placed


def _touching(r: _Request, Rs: np.ndarray, probs: np.ndarray, target, shapes: list, target_index: int,
              table_z: float, rng: np.random.Generator, clearance: float):
    """A resting pose of ``r`` whose footprint touches ``target``'s (gap under 0.2 mm) and keeps
    ``clearance`` from every other footprint."""
    c = np.asarray(target.centroid.coords[0])
    for _attempt in range(200):
        k = r.rest if r.rest is not None else int(rng.choice(len(Rs), p=probs))
        yaw = np.radians(r.yaw_deg) if r.yaw_deg is not None else rng.uniform(0, 2 * np.pi)
        ang = rng.uniform(0, 2 * np.pi)
        u = np.array([np.cos(ang), np.sin(ang)])

        def at(d: float, k: int = k, u: np.ndarray = u, yaw: float = yaw):
            T = resting_pose(r.mesh, Rs[k], tuple(c + d * u), yaw, table_z)
            return T, _footprint(r.mesh, T)

        lo, hi = 0.0, 0.5
        if at(hi)[1].distance(target) <= 0:
            continue
        for _ in range(40):  # the smallest distance that does not overlap: touching
            mid = (lo + hi) / 2
            if at(mid)[1].distance(target) > 0:
                hi = mid
            else:
                lo = mid
        T, fp = at(hi)
        if fp.distance(target) > 2e-4:
            continue
        if all(fp.distance(s) >= clearance for j, s in enumerate(shapes) if j != target_index):
            return T, fp
    raise InputError(f"{r.where}.touch: could not place {r.model} touching {r.touch!r} without overlapping "
                     "another object")


def _part_request(model: str, rng: np.random.Generator | None = None, **kw: Any) -> _Request:
    colour = DEFAULT_COLOURS.get(model, METAL_COLOUR)
    if rng is not None and model not in DEFAULT_COLOURS:  # plating varies a little between parts
        colour = tuple(float(np.clip(c * rng.uniform(0.92, 1.05), 0, 1)) for c in colour)
    return _Request(model, parts.part_mesh(model), parts.SYMMETRY[model], parts.MATERIAL[model],
                    colour, **kw)


def random_scene(counts: dict[str, int], seed: int = 0, centre: tuple[float, float] = (0.45, 0.0),
                 radius: float = 0.06, table_z: float = 0.0, name: str | None = None,
                 clearance_mm: float = 3.0) -> Scene:
    """``counts[model]`` instances of each procedural part at random stable, non-overlapping poses
    within ``radius`` (m) of ``centre``. Deterministic for a seed."""
    rng = np.random.default_rng(seed)
    reqs = []
    for model, n in counts.items():
        if model not in parts.PART_NAMES:
            raise InputError(f"random scene: unknown part {model!r}; the parts are {', '.join(parts.PART_NAMES)}")
        reqs += [_part_request(model, rng) for _ in range(int(n))]
    objs = _place(reqs, centre, radius, table_z, rng, clearance_mm / 1000.0, "random scene")
    return Scene(name or f"random_{seed}", objs, table_z, tuple(centre), paper=Paper(tuple(centre), seed=seed),
                 seed=seed)


# ---------------------------------------------------------------------------------------------
# scene files

_TOP_KEYS = {"name", "table_z", "centre", "radius", "seed", "clearance_mm", "random", "objects", "lights",
             "paper_size", "distractors", "world"}
_OBJ_KEYS = {"model", "name", "xy", "yaw_deg", "rest", "material", "colour", "mesh", "units", "symmetry", "frame",
             "touch"}
_WORLD_KEYS = {"bench", "bench_height", "mat_thickness", "robot_base", "wall_x"}
#: materials: the ray caster draws the metallic ones as metal, the rest as matte; the physically
#: based renderer has a BSDF for each (fitngp.sim.pbr)
MATERIALS = ("metal", "steel", "aluminium", "matte", "plastic")
_LIGHT_KEYS = {"position", "intensity", "radius", "shadows"}


class _Ctx:
    def __init__(self, doc):
        self.doc = doc

    def fail(self, path: tuple, msg: str) -> InputError:
        line = self.doc.line(tuple(str(p) for p in path))
        where = self.doc.file if line is None else f"{self.doc.file}:{line}"
        key = ".".join(str(p) for p in path) or "(top level)"
        return InputError(f"{where}: {key}: {msg}")

    def number(self, v: Any, path: tuple, lo: float | None = None, hi: float | None = None) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.fail(path, f"expected a number, got {v!r}")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise self.fail(path, f"{v} is out of range [{lo}, {hi}]")
        return float(v)

    def vector(self, v: Any, n: int, path: tuple) -> tuple[float, ...]:
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise self.fail(path, f"expected a list of {n} numbers, got {v!r}")
        return tuple(self.number(x, path) for x in v)

    def mapping(self, v: Any, keys: set[str], path: tuple) -> dict:
        if not isinstance(v, dict):
            raise self.fail(path, f"expected a mapping, got {type(v).__name__}")
        bad = sorted(set(map(str, v)) - keys)
        if bad:
            raise self.fail((*path, bad[0]), f"unknown key; allowed: {', '.join(sorted(keys))}")
        return v


def load_scene_file(path: str | Path) -> Scene:
    """A scene from a YAML file (format in the module doc). Raises :class:`InputError` naming the
    file, line and key of the first mistake."""
    from fitngp.options import ConfigError, load_yaml

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: scene file not found")
    try:
        doc = load_yaml(path)
    except ConfigError as e:
        raise InputError(str(e)) from None
    ctx = _Ctx(doc)
    d = ctx.mapping(doc.data, _TOP_KEYS, ())
    seed = int(ctx.number(d.get("seed", 0), ("seed",), 0))
    rng = np.random.default_rng(seed)
    table_z = ctx.number(d.get("table_z", 0.0), ("table_z",), -2, 2)
    centre = ctx.vector(d.get("centre", (0.45, 0.0)), 2, ("centre",))
    radius = ctx.number(d.get("radius", 0.06), ("radius",), 0.001, 2)
    clearance = ctx.number(d.get("clearance_mm", 3.0), ("clearance_mm",), 0, 100) / 1000.0
    paper_size = ctx.vector(d.get("paper_size", (0.6, 0.6)), 2, ("paper_size",))
    reqs: list[_Request] = []
    objs = d.get("objects", []) or []
    if not isinstance(objs, list):
        raise ctx.fail(("objects",), "expected a list of objects")
    dis = d.get("distractors", []) or []
    if not isinstance(dis, list):
        raise ctx.fail(("distractors",), "expected a list of distractors (objects in no catalogue)")
    items = [("objects", i, o) for i, o in enumerate(objs)] + [("distractors", i, o) for i, o in enumerate(dis)]
    for section, i, o in items:
        p = (section, i)
        o = ctx.mapping(o, _OBJ_KEYS, p)
        where = f"{path}: {section}[{i}]"
        model = o.get("model")
        if not isinstance(model, str) or not model:
            raise ctx.fail((*p, "model"), "each object needs a 'model' (a part name, or a name with 'mesh')")
        if "mesh" in o:
            mesh_path = Path(str(o["mesh"]))
            if not mesh_path.is_absolute():
                mesh_path = path.parent / mesh_path
            units = o.get("units")
            if units not in ("mm", "cm", "m"):
                raise ctx.fail((*p, "units"), "a mesh needs 'units': mm, cm or m")
            try:
                mesh = parts.load_mesh(mesh_path, units)
            except InputError as e:
                raise ctx.fail((*p, "mesh"), str(e)) from None
            frame = o.get("frame", "centred")
            if frame not in ("centred", "file"):
                raise ctx.fail((*p, "frame"), f"{frame!r}: use centred (the truth's origin at the mesh's "
                                              "bounding-box centre) or file (the mesh file's own frame)")
            if frame == "centred":
                mesh.apply_translation(-mesh.bounds.mean(axis=0))  # canonical origin: bbox centre
            if "symmetry" not in o and section == "objects":
                raise ctx.fail((*p, "symmetry"), "a mesh needs its 'symmetry' (none, cyclic:N, ...)")
            req = _Request(model, mesh, "none", "matte", (0.6, 0.6, 0.6))
        elif model in parts.PART_NAMES:
            req = _part_request(model, rng)
        else:
            raise ctx.fail((*p, "model"), f"unknown part {model!r}; use one of {', '.join(parts.PART_NAMES)} "
                                          "or give 'mesh' and 'units'")
        if "symmetry" in o:
            try:
                req.symmetry = check_symmetry(o["symmetry"], where)
            except InputError as e:
                raise ctx.fail((*p, "symmetry"), str(e).split(": ", 2)[-1]) from None
        if "material" in o:
            if o["material"] not in MATERIALS:
                raise ctx.fail((*p, "material"), f"{o['material']!r}: use one of {', '.join(MATERIALS)}")
            req.material = o["material"]
        if "colour" in o:
            req.colour = tuple(ctx.number(c, (*p, "colour"), 0, 1) for c in ctx.vector(o["colour"], 3, (*p, "colour")))
        if "name" in o:
            req.name = str(o["name"])
        if "xy" in o:
            req.xy = ctx.vector(o["xy"], 2, (*p, "xy"))
        if "yaw_deg" in o:
            req.yaw_deg = ctx.number(o["yaw_deg"], (*p, "yaw_deg"))
        if "rest" in o:
            r = o["rest"]
            if isinstance(r, bool) or not isinstance(r, int) or r < 0:
                raise ctx.fail((*p, "rest"), f"expected a resting-pose index 0, 1, …, got {r!r}")
            req.rest = r
        if "touch" in o:
            req.touch = str(o["touch"])
        req.where = where
        req.distractor = section == "distractors"
        reqs.append(req)
    rnd = d.get("random", {}) or {}
    if not isinstance(rnd, dict):
        raise ctx.fail(("random",), "expected a mapping part name → count")
    for model, n in rnd.items():
        if model not in parts.PART_NAMES:
            raise ctx.fail(("random", model), f"unknown part; use one of {', '.join(parts.PART_NAMES)}")
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ctx.fail(("random", model), f"expected a count ≥ 0, got {n!r}")
        reqs += [_part_request(model, rng) for _ in range(n)]
    lights = []
    lraw = d.get("lights", []) or []
    if not isinstance(lraw, list):
        raise ctx.fail(("lights",), "expected a list of lights")
    for i, li in enumerate(lraw):
        p = ("lights", i)
        li = ctx.mapping(li, _LIGHT_KEYS, p)
        if "position" not in li:
            raise ctx.fail(p, "a light needs a 'position' [x, y, z] in metres")
        lights.append(Light(ctx.vector(li["position"], 3, (*p, "position")),
                            ctx.number(li.get("intensity", 1.0), (*p, "intensity"), 0, 100),
                            ctx.number(li.get("radius", 0.05), (*p, "radius"), 0, 5),
                            bool(li.get("shadows", True))))
    try:
        placed = _place(reqs, centre, radius, table_z, rng, clearance, str(path))
    except InputError as e:
        line = doc.line(("objects",)) or doc.line(("random",))
        msg = str(e)
        raise InputError(msg if msg.startswith(str(path)) else f"{path}:{line}: {msg}") from None
    world = None
    if d.get("world") is not None and d.get("world") is not False:
        w = d["world"]
        w = {} if w is True else ctx.mapping(w, _WORLD_KEYS, ("world",))
        kw: dict[str, Any] = {}
        if "bench" in w:
            kw["bench"] = ctx.vector(w["bench"], 4, ("world", "bench"))
        for k in ("bench_height", "mat_thickness"):
            if k in w:
                kw[k] = ctx.number(w[k], ("world", k), 0, 5)
        if "wall_x" in w:
            kw["wall_x"] = None if w["wall_x"] is None else ctx.number(w["wall_x"], ("world", "wall_x"), -5, 5)
        if "robot_base" in w:
            kw["robot_base"] = bool(w["robot_base"])
        world = World(**kw)
    flags = [r.distractor for r in reqs]
    objects = [o for o, f in zip(placed, flags) if not f]
    distractors = [o for o, f in zip(placed, flags) if f]
    name = str(d.get("name", path.stem))
    return Scene(name, objects, table_z, centre, lights, Paper(centre, paper_size, seed), seed=seed,
                 distractors=distractors, world=world)


def scene_names() -> list[str]:
    """The built-in scenes."""
    return sorted(p.stem for p in SCENE_DIR.glob("*.yaml"))


def load_scene(name_or_path: str | Path) -> Scene:
    """A built-in scene by name (:func:`scene_names`) or a scene YAML file by path."""
    s = str(name_or_path)
    if s in scene_names():
        return load_scene_file(SCENE_DIR / f"{s}.yaml")
    p = Path(s)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return load_scene_file(p)
    raise InputError(f"unknown scene {s!r}; built-in scenes: {', '.join(scene_names())}, or pass a scene YAML file")
