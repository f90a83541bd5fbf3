"""Fit results: selection (symmetry-aware NMS, expected counts, margins), poses.json, BOP CSV, errors.

``poses.json`` (docs/DESIGN.md)::

    {"frame": "base", "units": "m",
     "objects": [{"name": "m8_nut_1", "model": "m8_nut", "base_T_obj": [[...]], "position_m": [...],
                  "quaternion_xyzw": [...], "fitness": 0.83, "margin": 0.12, "symmetry": "dihedral:6",
                  "spin_observable": true, "spin_from": "views",
                  "error": {"translation_mm": 0.4, "rotation_deg": 0.9}}]}

``base_T_obj`` there is the canonical representative of the pose under the model's symmetry
(the equivalent rotation closest to the identity), so that repeated runs report the same
matrix for the same physical pose; ``error`` only where the truth is known.
The BOP CSV (``scene_id,im_id,obj_id,score,R,t,time``) gives the poses in the reference view's
camera frame, t in mm, R row-major, obj_id = catalogue index + 1.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fitngp.errors import InputError
from fitngp.fitting.models import ObjectModel
from fitngp.fitting.symmetry import Symmetry, parse_symmetry
from fitngp.geometry import invert, make_T, to_xyz_quat
from fitngp.io import atomic_write_json, atomic_write_text, read_json


@dataclass
class FitResult:
    """One fitted object instance."""

    name: str                 # instance name, e.g. m8_nut_1
    model: str                # catalogue model name
    model_index: int          # index in the catalogue (BOP obj_id − 1)
    base_T_obj: np.ndarray    # (4, 4) as fitted
    fitness: float
    margin: float             # the ranking score's lead over the best distinct runner-up at the same place
                              # (score: fitness − fit.clutter_weight × clutter; results.select)
    symmetry: Symmetry
    proposal: int = -1        # index of the proposal it grew from
    hypothesis: int = -1      # row of the optimised batch it grew from
    runner_up: str = ""       # what the runner-up was ("m8x30_hex_bolt", "m8_nut (other pose)")
    error: dict | None = None
    # the spin about the symmetry axis: True refined from the field (fitting/spin.py) or the
    # captured views (fitting/spin_views.py), False observable in neither (left as fitted: do not
    # rely on it), None not applicable / not run; spin_from: "field", "views" or ""
    spin_observable: bool | None = None
    spin_from: str = ""
    # the runner-up when it is another model (its catalogue index and pose; not written out):
    # where the field cannot tell the two apart, the views decide (fit.views_model_margin)
    runner_up_model: int = -1
    runner_up_T: np.ndarray | None = field(default=None, repr=False)
    runner_up_fitness: float | None = field(default=None, repr=False)
    model_from: str = "field"  # "field", or "views" where they overruled the field's choice
    # how sure the fit is (fitting/confidence.py): P(within 5 mm / 5°), and what it was read from
    confidence: float | None = None
    confidence_features: dict | None = None
    extra: dict = field(default_factory=dict, repr=False)  # more keys for poses.json (the rescan's record)

    @property
    def canonical_T(self) -> np.ndarray:
        """The pose's canonical representative under the symmetry (BOP convention)."""
        return make_T(self.symmetry.canonical(self.base_T_obj[:3, :3]), self.base_T_obj[:3, 3])

    @property
    def position(self) -> np.ndarray:
        return self.base_T_obj[:3, 3].copy()

    def to_json(self) -> dict:
        T = self.canonical_T
        d = {"name": self.name, "model": self.model, "base_T_obj": T.tolist(),
             "position_m": [float(v) for v in T[:3, 3]],
             "quaternion_xyzw": [float(v) for v in to_xyz_quat(T)[3:]],
             "fitness": round(float(self.fitness), 6), "margin": round(float(self.margin), 6),
             "symmetry": self.symmetry.name}
        if self.spin_observable is not None:
            d["spin_observable"] = self.spin_observable
        if self.spin_from:
            d["spin_from"] = self.spin_from
        if self.model_from != "field":
            d["model_from"] = self.model_from
        if self.confidence is not None:
            d["confidence"] = self.confidence
            d["confidence_features"] = self.confidence_features
        if self.error is not None:
            d["error"] = self.error
        return d


@dataclass
class Candidate:
    """An optimised hypothesis, before selection."""

    model_index: int
    T: np.ndarray
    fitness: float
    proposal: int
    model: ObjectModel
    hypothesis: int = -1
    clutter: float = 0.0   # the matter about the pose that the model does not explain (fitting/clutter.py)

    @property
    def symmetry(self) -> Symmetry:
        return self.model.symmetry

    @property
    def diameter(self) -> float:
        return self.model.diameter


def same_pose(a: Candidate, b: Candidate, t_thr: float, r_thr_deg: float) -> bool:
    """Same model and the same pose under its symmetry (SE(3), symmetry-aware)."""
    if a.model_index != b.model_index:
        return False
    if np.linalg.norm(a.T[:3, 3] - b.T[:3, 3]) > t_thr:
        return False
    return a.symmetry.rotation_error_deg(a.T[:3, :3], b.T[:3, :3]) <= r_thr_deg


def _inside_fraction(a: Candidate, b: Candidate, shrink: float = 0.0005, n: int = 256, hollow: float = 0.25) -> float:
    """Fraction of a's surface points inside b's (slightly shrunk) model bounding box, or, where
    b's model fills less than ``hollow`` of its box (an L bracket: 18 %), inside b's model itself
    (farther than ``shrink`` from its surface): a bolt lying in the bracket's corner is inside the
    bracket's box but not in the bracket."""
    P = a.model.points[:n].astype(float) @ a.T[:3, :3].T + a.T[:3, 3]
    local = (P - b.T[:3, 3]) @ b.T[:3, :3]
    lo, hi = b.model.mesh.bounds[0] + shrink, b.model.mesh.bounds[1] - shrink
    inside = np.all((local > lo) & (local < hi), axis=1)
    box_mm3 = float(np.prod(b.model.mesh.extents)) * 1e9
    if inside.any() and box_mm3 > 0 and b.model.volume_mm3 < hollow * box_mm3:
        from fitngp.fitting.clutter import surface_tree

        k = np.nonzero(inside)[0]
        deep = surface_tree(b.model).query(local[k], distance_upper_bound=shrink)[0] > shrink
        inside[k] = deep & b.model.solid.contains(local[k])
    return float(inside.mean())


def overlaps(a: Candidate, b: Candidate, factor: float, max_inside: float = 0.25) -> bool:
    """Two objects cannot both be there: their centres are closer than factor × the smaller
    diameter, or a quarter of one's surface lies inside the other's bounding box (a nut fitted
    into a bolt's hex head)."""
    d = float(np.linalg.norm(a.T[:3, 3] - b.T[:3, 3]))
    if d < factor * min(a.diameter, b.diameter):
        return True
    if d > 0.5 * (a.diameter + b.diameter):
        return False
    return _inside_fraction(a, b) > max_inside or _inside_fraction(b, a) > max_inside


def select(cands: list[Candidate], names: list[str], counts: list[int | None], min_fitness: float,
           t_thr: float, r_thr_deg: float, overlap: float, clutter_weight: float = 0.0, max_clutter: float = 1.0,
           small: tuple[float, float] = (0.0, 0.0)) -> tuple[list[FitResult], list[Candidate]]:
    """Greedy SE(3) non-maximum suppression with expected counts; margins to distinct runners-up.

    Candidates are taken in the order of ``fitness − clutter_weight × clutter``; a candidate
    needs ``fitness ≥ min_fitness`` (the fitness alone; a model of diameter under ``small[0]``:
    ``small[1]``, FitConfig.small_model_m) and ``clutter ≤ max_clutter``. A
    result's margin is that score's lead over its runner-up. Returns (accepted results, the
    best candidate of every proposal that nothing explains).
    """
    def score(c: Candidate) -> float:
        return c.fitness - clutter_weight * c.clutter

    order = sorted(range(len(cands)), key=lambda k: -score(cands[k]))
    kept: list[int] = []
    used = [0] * len(names)
    for k in order:
        c = cands[k]
        need = max(min_fitness, small[1]) if c.diameter < small[0] else min_fitness
        if c.fitness < need or c.clutter > max_clutter:
            continue
        cap = counts[c.model_index]
        if cap is not None and used[c.model_index] >= cap:
            continue
        if any(overlaps(c, cands[j], overlap) or same_pose(c, cands[j], t_thr, r_thr_deg) for j in kept):
            continue
        kept.append(k)
        used[c.model_index] += 1
    results = []
    seq = [0] * len(names)
    for k in kept:
        c = cands[k]
        runner, rname, rother = None, "", None
        for j in order:
            o = cands[j]
            if j == k or not overlaps(c, o, overlap) or same_pose(c, o, t_thr, r_thr_deg):
                continue
            runner = score(o)
            rname = names[o.model_index] + (" (other pose)" if o.model_index == c.model_index else "")
            rother = o if o.model_index != c.model_index else None
            break
        seq[c.model_index] += 1
        results.append(FitResult(name=f"{names[c.model_index]}_{seq[c.model_index]}", model=names[c.model_index],
                                 model_index=c.model_index, base_T_obj=c.T, fitness=c.fitness,
                                 margin=score(c) - runner if runner is not None else c.fitness,
                                 symmetry=c.symmetry, proposal=c.proposal, runner_up=rname,
                                 hypothesis=c.hypothesis,
                                 runner_up_model=rother.model_index if rother is not None else -1,
                                 runner_up_T=rother.T.copy() if rother is not None else None,
                                 runner_up_fitness=rother.fitness if rother is not None else None))
    explained = {cands[k].proposal for k in kept}
    unexplained = []
    for p in sorted({c.proposal for c in cands} - explained):
        best = max((c for c in cands if c.proposal == p), key=score)
        unexplained.append(best)
    return results, unexplained


def renumber(results: list[FitResult]) -> list[FitResult]:
    """Name the results ``model_k`` again, k counting each model's results in list order (after
    results were merged or dropped); returns the list."""
    seq: dict[str, int] = {}
    for r in results:
        seq[r.model] = seq.get(r.model, 0) + 1
        r.name = f"{r.model}_{seq[r.model]}"
    return results


def result_from_json(d: dict, names: list[str]) -> FitResult:
    """A result of poses.json (:meth:`FitResult.to_json`) again; raises InputError naming the field."""
    try:
        r = FitResult(name=str(d["name"]), model=str(d["model"]), model_index=names.index(str(d["model"])),
                      base_T_obj=np.asarray(d["base_T_obj"], float), fitness=float(d["fitness"]),
                      margin=float(d["margin"]), symmetry=parse_symmetry(d.get("symmetry", "none")),
                      spin_observable=d.get("spin_observable"), spin_from=d.get("spin_from", ""),
                      model_from=d.get("model_from", "field"), confidence=d.get("confidence"),
                      confidence_features=d.get("confidence_features"), error=d.get("error"))
    except (KeyError, ValueError, TypeError) as e:
        raise InputError(f"poses.json: object {d.get('name', '?')}: {e} (rerun the fit stage to rewrite it)") from None
    r.extra = {k: d[k] for k in ("rescan",) if k in d}
    return r


def write_poses_json(path: str | Path, results: list[FitResult], models: dict | None = None,
                     extra: dict | None = None) -> None:
    """poses.json; with ``models`` (name → ObjectModel), each pose of a model whose mesh file is not
    in its canonical frame also gets ``base_T_file``: the pose of the mesh FILE's own frame."""
    objs = []
    for r in results:
        d = r.to_json()
        m = (models or {}).get(r.model)
        F = getattr(m, "file_T_model", None)
        if m is not None and F is not None and not np.array_equal(F, np.eye(4)):
            d["base_T_file"] = m.to_file_frame(np.asarray(d["base_T_obj"], float)).tolist()
        d.update(getattr(r, "extra", None) or {})
        objs.append(d)
    atomic_write_json(path, {"frame": "base", "units": "m", "objects": objs, **(extra or {})})


def write_bop_csv(path: str | Path, results: list[FitResult], base_T_cam: np.ndarray | None = None,
                  scene_id: int = 0, im_id: int = 0, seconds: float = -1.0) -> None:
    """BOP 19 results CSV; poses in the camera frame of ``base_T_cam`` (base frame when None)."""
    lines = ["scene_id,im_id,obj_id,score,R,t,time"]
    cam_T_base = np.eye(4) if base_T_cam is None else invert(np.asarray(base_T_cam, float))
    for r in results:
        T = cam_T_base @ r.canonical_T
        R = " ".join(f"{v:.8f}" for v in T[:3, :3].reshape(-1))
        t = " ".join(f"{v:.5f}" for v in T[:3, 3] * 1000.0)
        lines.append(f"{scene_id},{im_id},{r.model_index + 1},{r.fitness:.6f},{R},{t},{seconds:.3f}")
    atomic_write_text(path, "\n".join(lines) + "\n")


@dataclass
class TruthObject:
    name: str
    model: str
    base_T_obj: np.ndarray
    symmetry: Symmetry


def load_truth(path: str | Path) -> tuple[list[TruthObject], dict]:
    """The objects of a truth.json (docs/dev/CONTRACTS.md) and the whole document."""
    doc = read_json(path, InputError, "truth file not found")
    objs = []
    for i, o in enumerate(doc.get("objects", [])):
        try:
            T = np.asarray(o["base_T_obj"], float)
            if T.shape != (4, 4):
                raise ValueError("base_T_obj must be 4×4")
            objs.append(TruthObject(str(o.get("name", f"object_{i}")), str(o["model"]), T,
                                    parse_symmetry(o.get("symmetry", "none"))))
        except (KeyError, ValueError, TypeError) as e:
            raise InputError(f"{path}: objects[{i}]: {e}") from None
    return objs, doc
