"""The whole configuration: one typed section per component, composed shallowly.

A config file is a YAML mapping with the sections below; every section is optional and falls
back to its documented defaults. ``extends: other.yaml`` (relative to the file) loads that file
first and overrides it key by key within each section, so presets stay small.

    fitngp --config config/sim.yaml ...

An unknown key, a wrong type, a missing file or a value out of range raises ONE
:class:`fitngp.options.ConfigError` naming the file, the line, the key and what is allowed.
"""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import field as _field
from pathlib import Path
from typing import Any

import numpy as np

from fitngp.calibration.config import BoardConfig, CalibrationConfig
from fitngp.cell.config import CellConfig, RescanConfig, ScanConfig
from fitngp.drivers.config import ArmConfig, CameraConfig, GripperConfig
from fitngp.fitting.config import FieldConfig, FitConfig, ObjectsConfig
from fitngp.options import ConfigError, YamlDoc, build, load_yaml, merge, with_overrides
from fitngp.resources import config_dir, shipped
from fitngp.sim.config import SimConfig

__all__ = ["Config", "DEFAULT_CONFIG", "SECTION_TYPES", "check_files", "load_config", "with_overrides"]

DEFAULT_CONFIG = config_dir() / "sim.yaml"


@dataclass(frozen=True)
class Config:
    """Everything a run needs. ``source`` is the file it came from (for messages and runs)."""

    cell: CellConfig = _field(default_factory=CellConfig)
    arm: ArmConfig = _field(default_factory=ArmConfig)
    camera: CameraConfig = _field(default_factory=CameraConfig)
    gripper: GripperConfig = _field(default_factory=GripperConfig)
    scan: ScanConfig = _field(default_factory=ScanConfig)
    field: FieldConfig = _field(default_factory=FieldConfig)
    fit: FitConfig = _field(default_factory=FitConfig)
    rescan: RescanConfig = _field(default_factory=RescanConfig)
    objects: ObjectsConfig = _field(default_factory=ObjectsConfig)
    sim: SimConfig = _field(default_factory=SimConfig)
    board: BoardConfig = _field(default_factory=BoardConfig)
    calibration: CalibrationConfig = _field(default_factory=CalibrationConfig)
    source: str = ""

    def resolve(self, path: str | Path) -> Path:
        """A path from the config: absolute or existing as given, ``config/...`` in the shipped
        configs (the checkout's or the installed package's), else relative to the checkout."""
        return shipped(path)

    def output(self, path: str | Path) -> Path:
        """A folder the cell writes into (``calibration.out``, ``cell.runs_dir``): absolute as
        given, else under the current directory — never beside the config or in the package."""
        p = Path(path).expanduser()
        return p if p.is_absolute() else Path.cwd() / p


SECTION_TYPES = {
    "cell": CellConfig, "arm": ArmConfig, "camera": CameraConfig, "gripper": GripperConfig,
    "scan": ScanConfig, "field": FieldConfig, "fit": FitConfig, "rescan": RescanConfig, "objects": ObjectsConfig,
    "sim": SimConfig, "board": BoardConfig, "calibration": CalibrationConfig,
}


def _load_layers(path: Path, seen: tuple[Path, ...] = ()) -> list[YamlDoc]:
    doc = load_yaml(path)
    layers: list[YamlDoc] = []
    parent = doc.data.pop("extends", None)
    if parent is not None:
        if not isinstance(parent, str):
            raise ConfigError(path, doc.line(("extends",)), "extends", "expected a file name (string)")
        ppath = (path.parent / parent).resolve()
        if ppath in seen:
            raise ConfigError(path, doc.line(("extends",)), "extends", f"{parent} extends itself in a loop")
        if not ppath.is_file():
            raise ConfigError(path, doc.line(("extends",)), "extends", f"{ppath} does not exist")
        layers = _load_layers(ppath, (*seen, ppath))
    layers.append(doc)
    return layers


def _where(layers: list[YamlDoc], section: str, key: str) -> tuple[str, int | None]:
    """The file and line that set ``section.key`` last (the top file when none did)."""
    for doc in reversed(layers):
        value = doc.data.get(section)
        if isinstance(value, dict) and key in value:
            return doc.file, doc.line((section, key))
    return layers[-1].file, None


def _set_by(layers: list[YamlDoc], path: tuple[str, ...]) -> tuple[str, int | None]:
    return _where_deep(layers, ".".join(path))


def _check_across(config: Config, layers: list[YamlDoc]) -> None:
    """Checks that need two sections: a real arm's payload lighter than its gripper alone, an
    injected sim fault at a view the scan never visits (the faults are keyed by view index), or at
    a training step the field never reaches."""
    from fitngp.cell.scan.viewpoints import select_viewpoints
    from fitngp.drivers.config import GRIPPER_MASS_KG

    arm, gripper = config.arm, config.gripper
    if arm.driver == "ur" and gripper.driver in ("robotiq", "robotiq_urcap"):
        mass = GRIPPER_MASS_KG[gripper.model]
        if arm.payload_kg < mass:
            file, line = _where(layers, "arm", "payload_kg")
            raise ConfigError(file, line, "arm.payload_kg",
                              f"{arm.payload_kg:g} kg is less than the Robotiq {gripper.model} gripper alone "
                              f"({mass:g} kg): set the whole tool's mass (gripper + camera + mount, about "
                              f"{mass + 0.3:.2f} kg) and its centre of gravity in arm.payload_cog; the driver's "
                              "setPayload overrides the pendant's payload, and one set too low means protective "
                              "stops and following errors")
    faults = config.sim.faults
    names = ("protective_stop_at_view", "disconnect_at_view", "stall_at_view", "camera_timeout_at_view")
    if any(getattr(faults, n) >= 0 for n in names):
        selected = sorted(v.index for v in select_viewpoints(config.scan))
        for name in names:
            at = getattr(faults, name)
            if at >= 0 and at not in selected:
                file, line = _set_by(layers, ("sim", "faults", name))
                shown = ", ".join(map(str, selected[:12])) + (" …" if len(selected) > 12 else "")
                raise ConfigError(file, line, f"sim.faults.{name}",
                                  f"{at} never comes: view {at} is not one of the scan's {len(selected)} views "
                                  f"(scan.views, scan.views_per_ring, scan.seed): use one of {shown}, or -1 for "
                                  "no fault")
    for name in ("checkpoint_error_at_step", "device_lost_at_step"):
        at = getattr(faults, name)
        if at > config.field.max_steps:
            file, line = _set_by(layers, ("sim", "faults", name))
            raise ConfigError(file, line, f"sim.faults.{name}", f"{at} never comes: the field trains "
                              f"{config.field.max_steps} steps (field.max_steps); use 0..{config.field.max_steps}, "
                              "or -1 for no fault")


def check_files(config: Config, layers: list[YamlDoc] | None = None) -> None:
    """Refuse a config whose referenced files are not there, before any device moves: an explicit
    ``camera.hand_eye_file``, the ``objects.catalogue`` (and its meshes), and a simulated cell's
    ``sim.scene``. Raises ONE ConfigError (file:line where the key was set)."""
    from fitngp.cell.hand_eye import CURRENT

    layers = layers or []

    def fail(section: str, key: str, message: str) -> None:
        file, line = _where(layers, section, key) if layers else (config.source or None, None)
        raise ConfigError(file, line, f"{section}.{key}", message)

    name = str(config.camera.hand_eye_file or "").strip()
    if name and name != CURRENT and not config.resolve(name).is_file():
        fail("camera", "hand_eye_file", f"{name}: no such file; run fitngp calibrate, or use 'current' "
             "(the cell's current calibration) or '' (the nominal tcp_T_cam)")
    catalogue = config.resolve(config.objects.catalogue)
    if not catalogue.is_file():
        fail("objects", "catalogue", f"{config.objects.catalogue}: no such file; name an object catalogue YAML "
             "(config/objects/ has the shipped ones)")
    from fitngp.errors import InputError
    from fitngp.fitting.catalogue import load_catalogue

    try:
        loaded = load_catalogue(catalogue, n_points=64)
    except InputError as e:
        fail("objects", "catalogue", str(e))
    bad = catalogue_symmetry_mismatch(loaded, catalogue)
    if bad:
        fail("objects", "catalogue", bad)
    from fitngp.sim.scene import scene_names

    scene = config.sim.scene
    if scene not in scene_names() and not Path(scene).is_file():
        fail("sim", "scene", f"{scene!r}: unknown scene; built-in scenes: {', '.join(scene_names())}, "
                 "or a scene YAML file")


SYMMETRY_TOLERANCE = 0.01
"""A declared symmetry holds when the part's surface, moved by each of the symmetry's rotations,
lies on itself to within this fraction of the part's size (its diameter), beyond the gaps of the
surface samples the check uses."""


def symmetry_mismatch(model: Any, tolerance: float = SYMMETRY_TOLERANCE, n: int = 40000) -> str | None:
    """None when ``model``'s mesh has the symmetry its catalogue declares; else what fails.

    The surface is sampled densely (``n`` points, about its area centroid, which every symmetry
    keeps: a CAD export's canonical origin is estimated); each generator of the declared group (a
    turn about the axis, a flip, or for a body of revolution two odd angles) moves 2000 of the
    samples, and the 99th percentile of their distances to the nearest sample must stay within
    ``tolerance`` × the diameter of what an independent sample of the same surface shows (the
    samples' own gaps). Measured on the shipped meshes: a hex nut declared cyclic:5 is 0.49 mm off
    (allowed 0.31 mm), declared dihedral:6 0.16 mm; every shipped part passes its declared one.
    A flip may turn about any axis in the part's plane (a CAD frame's x need not be a mirror line)."""
    import trimesh
    from scipy.spatial import cKDTree

    sym = model.symmetry
    gens = sym.generators()
    if len(gens) == 0:
        return None
    mesh = model.mesh
    centre = mesh.area_faces @ mesh.triangles_center / mesh.area
    pts = np.asarray(trimesh.sample.sample_surface(mesh, n, seed=0)[0], float) - centre
    tree = cKDTree(pts)
    probe = pts[:: max(1, n // 2000)]
    other = np.asarray(trimesh.sample.sample_surface(mesh, len(probe), seed=1)[0], float) - centre
    floor = float(np.percentile(tree.query(other)[0], 99))
    tol = tolerance * float(model.diameter) + floor

    def off(R: np.ndarray) -> float:
        return float(np.percentile(tree.query(probe @ R.T)[0], 99))

    for R in gens:
        R = np.asarray(R, float)
        d = off(R)
        if d > tol and R[2, 2] < 0:
            period = 360.0 / max(sym.order, 1) if not sym.continuous else 1.0
            for psi in np.radians(np.arange(0.25, period, 0.25)):
                c, s_ = np.cos(psi), np.sin(psi)
                d = min(d, off(np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]]) @ R))
                if d <= tol:
                    break
        if d > tol:
            angle = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
            what = "flipped" if R[2, 2] < 0 else f"turned {angle:.0f}° about its axis"
            return (f"the mesh does not have the declared symmetry {sym.name!r}: {what}, its surface lies "
                    f"{1000 * d:.2f} mm from itself (allowed {1000 * tol:.2f} mm); declare the symmetry the part "
                    "has (none, cyclic:N, dihedral:N, revolution, revolution_flip)")
    return None


def catalogue_symmetry_mismatch(catalogue: Any, path: Path) -> str | None:
    """The first catalogue entry whose mesh lacks its declared symmetry, as one line naming the
    catalogue's file, line and entry (None when every one has it)."""
    doc = load_yaml(path)
    for i, model in enumerate(catalogue.models):
        why = symmetry_mismatch(model)
        if why:
            line = doc.line(("objects", str(i), "symmetry")) or doc.line(("objects", str(i)))
            where = f"{path}:{line}" if line else str(path)
            return f"{where}: objects[{i}: {model.name}].symmetry: {why}"
    return None


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None,
                files: bool = False) -> Config:
    """Load, validate and compose a config file (default ``config/sim.yaml``). A shipped preset
    is found by its ``config/...`` name from any folder. ``files``: check the files it names too
    (:func:`check_files`; ``fitngp config`` and ``fitngp run`` do)."""
    path = Path(path) if path is not None else DEFAULT_CONFIG
    if not path.exists() and path.parts and path.parts[0] == "config":
        path = shipped(path)
    layers = _load_layers(path)
    sections: dict[str, Any] = {}
    for doc in layers:
        for key, value in doc.data.items():
            if key not in SECTION_TYPES:
                raise ConfigError(doc.file, doc.line((key,)), key,
                                  f"unknown section; allowed sections: {', '.join(SECTION_TYPES)}, extends")
            if value is None:
                value = {}
            if not isinstance(value, dict):
                raise ConfigError(doc.file, doc.line((key,)), key, "a section must be a mapping of keys")
            # validate each layer on its own so errors point at the right file and line
            build(SECTION_TYPES[key], merge(sections.get(key, {}), value), doc, (key,))
            sections[key] = merge(sections.get(key, {}), value)
    for key, value in (overrides or {}).items():
        sections[key] = merge(sections.get(key, {}), value)
    built = {k: build(t, sections.get(k), None, (k,)) for k, t in SECTION_TYPES.items()}
    config = Config(**built, source=str(path))
    _check_across(config, layers)
    if files:
        check_files(config, layers)
    return config


# --- resuming a run with another config -------------------------------------------------------

RESUME_SAFE = ("field.budget_s", "field.device", "field.threads", "fit.device", "sim.realtime", "sim.faults.",
               "cell.runs_dir", "cell.name", "arm.host", "board.", "calibration.")
"""Keys a resume may change (prefixes end with a dot): where the work runs and how long it may
take, the rehearsal's faults, the controller's address; nothing a stage's result depends on."""

RESUME_NEVER = ("sim.scene", "scan.")
"""Keys a resume never changes: the scene and the scan plan (the frames on disk came from them)."""

STAGE_KEYS = {"scan": ("cell.", "arm.", "camera.", "gripper.", "scan.", "sim."), "field": ("field.",),
              "propose": ("fit.proposal_", "fit.search_", "cell.table_z"), "fit": ("fit.", "objects."),
              "rescan": ("rescan.", "fit.", "field.local_", "field.refine_poses", "field.pose_align_", "objects.")}
"""What each job stage depends on (prefixes)."""


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _matches(key: str, prefixes: tuple[str, ...]) -> bool:
    return any(key == p or (p.endswith((".", "_")) and key.startswith(p)) for p in prefixes)


def resume_config(run_config: Config, path: str | Path, done: set[str]) -> tuple[Config, list[str], list[str]]:
    """The config a resume of a run uses when ``--config path`` is given: the run's own config,
    with only the keys of :data:`RESUME_SAFE` that ``path`` changes applied. Returns (config,
    applied, kept): ``applied`` lists "key: old → new", ``kept`` the keys only finished stages
    (``done``) depend on, whose run values stay. A change to the scene, the scan plan, or a key an
    unfinished stage depends on is refused (ConfigError at the file and line that set it)."""
    from fitngp.cell.runs import config_to_dict

    new = load_config(path, files=True)
    old_flat, new_flat = _flat(config_to_dict(run_config)), _flat(config_to_dict(new))
    layers = _load_layers(Path(path) if Path(path).exists() else shipped(path))
    applied: list[str] = []
    kept: list[str] = []
    overrides: dict[str, Any] = {}
    for key in sorted(new_flat):
        old_v, new_v = old_flat.get(key), new_flat[key]
        if old_v == new_v:
            continue
        section, _, rest = key.partition(".")
        change = f"{key}: {old_v!r} → {new_v!r}"
        if _matches(key, RESUME_SAFE) and not _matches(key, RESUME_NEVER):
            applied.append(change)
            node = overrides.setdefault(section, {})
            *parents, leaf = rest.split(".")
            for p in parents:
                node = node.setdefault(p, {})
            node[leaf] = new_v
            continue
        needs = [s for s, prefixes in STAGE_KEYS.items() if _matches(key, prefixes) and s not in done]
        if _matches(key, RESUME_NEVER) or needs:
            why = ("the frames on disk were captured with it" if _matches(key, RESUME_NEVER)
                   else f"the unfinished {needs[0]} stage depends on it")
            file, line = _where_deep(layers, key)
            raise ConfigError(file, line, key, f"{old_v!r} in the run, {new_v!r} here: a resume may not change it "
                              f"({why}); leave it out of this config, or start a new run")
        kept.append(key)
    config = with_overrides(run_config, **overrides) if overrides else run_config
    return config, applied, kept


def _where_deep(layers: list[YamlDoc], key: str) -> tuple[str, int | None]:
    """The file and line that set the dotted ``key`` last (the top file when none did)."""
    path = tuple(key.split("."))
    for doc in reversed(layers):
        node: Any = doc.data
        for part in path:
            node = node.get(part) if isinstance(node, dict) else None
            if node is None:
                break
        else:
            return doc.file, doc.line(path)
    return layers[-1].file, None
