"""The matter around a fitted model that the model does not explain: its *clutter*.

The Fit-NGP fitness rewards density on the model's surface and penalises it just outside. On a
field that is soft and partly foggy (a physically based render, a real camera) a small model sunk
into a larger part scores as well as, or better than, the part's own model: an M3 nut inside an
M6 bolt's head reads 0.52 where the bolt itself reads 0.46 (the realistic suite's r1). What gives
it away is the space around it: the bolt's matter fills the shell about the nut, while the shell
about the bolt is empty.

The clutter of a pose is the mean occupancy (the fitness's own ``s``) over points of the model's
bounding box, grown by ``clutter_margin_m``, that lie more than ``clutter_gap_m`` outside the
model, leaving out those under the table plane: ~0.01–0.06 for the right model on the suite's
fields, 0.12–0.34 for a small model sunk into something bigger. The selection ranks candidates by
``fitness − clutter_weight × clutter`` (:func:`fitngp.fitting.results.select`); the fitness
itself, and the ``min_fitness`` test on it, are the paper's.

Parts that touch fill each other's shells: a bolt lying against an L bracket reads the bracket's
matter as clutter. Once the selection has accepted a part, :func:`clutter_beside` counts again the
clutter of the candidates next to it, leaving out the points that part explains (inside it or
within ``clutter_gap_m`` of its surface), and the selection runs again.

The clutter looks only at the shell about a model. A part that fits one end of something longer
(a socket screw on a hex key or a zip tie, an M6 bolt in an L bracket's corner) leaves the rest of
that thing outside its shell. :func:`cluster_coverage` asks the cluster's side of the question:
how much of the matter in the proposal's box the accepted parts explain (inside them or within
``clutter_gap_m`` of their surface). On the realistic suite's fields the right parts explained
51–100 % of their clusters, the false results 28–100 % (a socket screw on a zip tie: 38 %;
docs/fit.md, "Clusters the parts do not explain").
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from fitngp.fitting.config import FitConfig
from fitngp.fitting.fitness import beta_length, occupancy
from fitngp.fitting.models import ObjectModel


def plate_rule(cfg: FitConfig) -> dict:
    """The fit's plate rule (:func:`plate_box`) as keyword arguments: ``thin`` and ``plate``."""
    return {"thin": cfg.clutter_thin_m, "plate": (cfg.clutter_plate_ratio, cfg.clutter_plate_min_m)}


def plate_box(model: ObjectModel, thin: float, plate: tuple[float, float] = (0.0, 0.0)
              ) -> tuple[np.ndarray, np.ndarray] | None:
    """``(to_box, size)`` where the model is a plate, else None: its oriented box (model frame →
    box frame, whose axis 0 is the thin one) and the box's sides, m (cached on the model).

    A plate is a model whose smallest oriented box side is under ``thin``, or (``plate`` = (ratio,
    min side)) under ratio × its middle side where that is at least min side: a 1 mm shim, an
    8 mm base plate 80 × 150 mm. The field thickens a plate's faces (a bright one more) and fills
    its holes, so what lies over its outline is the plate's blur, not another part."""
    key = ("plate_box", round(thin, 6), tuple(round(float(v), 6) for v in plate))
    if key not in model.meta:
        model.meta[key] = None
        if thin > 0 or plate[0] > 0:
            from trimesh.bounds import oriented_bounds

            to_box, size = oriented_bounds(model.solid)   # the plate's own box, however its frame is turned
            order = np.argsort(size)
            a, b = float(size[order[0]]), float(size[order[1]])
            if a < thin or (plate[0] > 0 and b >= plate[1] and a < plate[0] * b):
                swap = np.eye(4)
                swap[:3, :3] = np.eye(3)[order]
                model.meta[key] = (swap @ to_box, np.asarray(size, float)[order])
    return model.meta[key]


def over_outline(points: np.ndarray, box: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(N,) whether model-frame ``points`` lie over or under a plate's outline (:func:`plate_box`)."""
    to_box, size = box
    Q = np.asarray(points, float) @ to_box[:3, :3].T + to_box[:3, 3]
    return np.all(np.abs(Q[:, 1:]) <= size[1:] / 2, axis=1)


def clutter_points(model: ObjectModel, margin: float, gap: float, n: int = 768, seed: int = 0,
                   thin: float = 0.0, plate: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """(≤ n, 3) points of the model's box grown by ``margin`` and more than ``gap`` outside the
    model, model frame, m (cached on the model). A plate (:func:`plate_box` with ``thin`` and
    ``plate``) keeps only the points beside its outline, none over or under it, nor in its holes."""
    key = ("clutter_points", round(margin, 6), round(gap, 6), n, seed, round(thin, 6),
           tuple(round(float(v), 6) for v in plate))
    if key in model.meta:
        return model.meta[key]
    mesh = model.solid
    rng = np.random.default_rng(seed)
    lo, hi = mesh.bounds
    P = rng.uniform(lo - margin, hi + margin, size=(6 * n, 3))
    dist, _ = surface_tree(model, seed).query(P)   # the part's own surface, not the hull's
    far = dist > gap
    out = np.zeros(len(P), bool)
    out[far] = ~mesh.contains(P[far])
    box = plate_box(model, thin, plate)
    if box is not None:
        out &= ~over_outline(P, box)
    pts = P[out][:n].astype(np.float32)
    model.meta[key] = pts
    return pts


def surface_tree(model: ObjectModel, seed: int = 0) -> cKDTree:
    """A kd-tree of 8000 samples of the model's surface, model frame (cached on the model)."""
    key = ("surface_tree", seed)
    if key not in model.meta:
        model.meta[key] = cKDTree(np.asarray(model.mesh.sample(8000, seed=seed), float))
    return model.meta[key]


def explained_by(points: np.ndarray, model: ObjectModel, T: np.ndarray, gap: float) -> np.ndarray:
    """(N,) whether each base-frame point lies inside ``model`` at pose ``T`` or within ``gap`` of its surface."""
    local = (np.asarray(points, float) - T[:3, 3]) @ T[:3, :3]
    near = surface_tree(model).query(local, distance_upper_bound=gap)[0] <= gap
    lo, hi = model.solid.bounds
    box = ~near & np.all((local >= lo) & (local <= hi), axis=1)
    near[box] = model.solid.contains(local[box])
    return near


COVERAGE_MAX_POINTS = 150_000
"""At most this many grid points per proposal box for :func:`cluster_coverage` (the grid's step grows)."""


def cluster_coverage(density_field, centre: np.ndarray, extent: np.ndarray,
                     placed: list[tuple[ObjectModel, np.ndarray]], cfg: FitConfig, floor_z: float | None,
                     step: float = 0.0007) -> float | None:
    """The fraction of the matter in a proposal's box that the ``placed`` parts ((model, pose) in
    the base frame) explain, or None where the box holds no matter.

    Matter is the grid points of the box (``centre`` ± ``extent`` / 2, a ``step`` grid, coarser
    where the box is large) whose occupancy reaches ``cfg.proposal_occupancy`` (the proposals' own
    threshold) and that lie above ``floor_z``; a point is explained when it is inside a part or
    within ``cfg.clutter_gap_m`` of its surface (:func:`explained_by`)."""
    centre, extent = np.asarray(centre, float), np.asarray(extent, float)
    if not np.all(extent > 0):
        return None
    step = max(step, float(np.prod(extent) / COVERAGE_MAX_POINTS) ** (1.0 / 3.0))
    axes = [np.arange(c - e / 2, c + e / 2 + 1e-9, step) for c, e in zip(centre, extent)]
    P = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    if floor_z is not None:
        P = P[P[:, 2] > floor_z]
    if not len(P):
        return None
    with torch.no_grad():
        occ = occupancy(density_field.density(torch.as_tensor(P, dtype=torch.float32,
                                                               device=density_field.device)).float(),
                        beta_length(cfg)).cpu().numpy()
    P = P[occ >= cfg.proposal_occupancy]
    if not len(P):
        return None
    covered = np.zeros(len(P), bool)
    reach = 0.5 * float(np.linalg.norm(extent))
    for m, T in placed:
        if np.linalg.norm(T[:3, 3] - centre) > reach + m.radius + cfg.clutter_gap_m:
            continue
        left = ~covered
        covered[left] = explained_by(P[left], m, T, cfg.clutter_gap_m)
        box = plate_box(m, **plate_rule(cfg))
        if box is not None:   # a plate explains its blur: the matter over its outline, at any height
            left = ~covered
            covered[left] = over_outline((P[left] - T[:3, 3]) @ T[:3, :3], box)
    return float(covered.mean())


def clutter_beside(density_field, model: ObjectModel, T: np.ndarray, neighbours: list[tuple[ObjectModel, np.ndarray]],
                   cfg: FitConfig, floor_z: float | None) -> float:
    """The clutter of ``model`` at ``T`` without the matter that ``neighbours`` ((model, pose) of
    accepted parts beside it) explain: the mean occupancy over the other clutter points (0 if none)."""
    P = clutter_points(model, cfg.clutter_margin_m, cfg.clutter_gap_m, **plate_rule(cfg)).astype(float)
    P = P @ T[:3, :3].T + T[:3, 3]
    keep = P[:, 2] > floor_z if floor_z is not None else np.ones(len(P), bool)
    for m, Tn in neighbours:
        keep &= ~explained_by(P, m, Tn, cfg.clutter_gap_m)
    if not keep.any():
        return 0.0
    with torch.no_grad():
        occ = occupancy(density_field.density(torch.as_tensor(P[keep], dtype=torch.float32,
                                                               device=density_field.device)).float(),
                        beta_length(cfg))
    return float(occ.mean())


def clutter(density_field, models: list[ObjectModel], model_index: np.ndarray, poses: np.ndarray,
            cfg: FitConfig, floor_z: float | None, chunk: int = 400_000) -> np.ndarray:
    """(H,) the clutter of each pose ``poses[h]`` (4, 4) of ``models[model_index[h]]``."""
    H = len(poses)
    if H == 0:
        return np.zeros(0)
    bl = beta_length(cfg)
    out = np.zeros(H)
    pts = [clutter_points(m, cfg.clutter_margin_m, cfg.clutter_gap_m, **plate_rule(cfg)) for m in models]
    dev = density_field.device
    per = max(1, chunk // max(len(p) for p in pts))
    for s in range(0, H, per):
        idx = range(s, min(H, s + per))
        Y = [pts[model_index[h]] @ poses[h][:3, :3].T.astype(np.float32) + poses[h][:3, 3].astype(np.float32)
             for h in idx]
        sizes = [len(y) for y in Y]
        flat = np.concatenate(Y)
        with torch.no_grad():
            occ = occupancy(density_field.density(torch.as_tensor(flat, device=dev)).float(), bl).cpu().numpy()
        keep = flat[:, 2] > floor_z if floor_z is not None else np.ones(len(flat), bool)
        for h, a, b in zip(idx, np.cumsum([0, *sizes[:-1]]), np.cumsum(sizes)):
            k = keep[a:b]
            out[h] = float(occ[a:b][k].mean()) if k.any() else 0.0
    return out
