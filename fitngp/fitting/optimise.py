"""Batched multi-hypothesis SE(3) optimisation of the Fit-NGP fitness.

Every hypothesis of every (proposal, model) group is one row of one batch: rotations (H, 3, 3),
translations (H, 3), a model index and a grid (proposal) index per row. Adam maximises the
fitness on the rotation tangent (lr 2.5e-2 rad) and the translation (lr 1e-3 m), 200 steps.

Two implementations of the same optimisation:

- ``plain`` (``FitConfig.fast = False``): autograd through the trilinear lookups with all
  surface and normal points and all hypotheses every step (what the probe measured at 85 ms
  per step, 16–18 s per object on 2 cores).
- ``fast`` (default): the value and its gradient come from the same 8-corner gather
  (:func:`fitngp.fitting.fitness.trilinear`), so there is no autograd graph; the rotation is
  updated on the left, ``R ← exp(Δ) R``, with the analytic tangent gradient
  ``Σ_k w_k (R x_k) × ∇s``; coarse-to-fine point counts (256 → 640 → 1280 per band); and after
  each coarse stage only the fittest third of each group's hypotheses carry on (never fewer
  than ``keep_min``). bench/fit_bench.py checks that pruning never changes the winner.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from fitngp.fitting.config import FitConfig
from fitngp.fitting.field.poses import rotvec_to_matrix
from fitngp.fitting.fitness import OccupancyGrids, SampleSet, trilinear

Progress = Callable[[str, float], None]


@dataclass
class Batch:
    """The hypotheses to optimise: one row each."""

    R: torch.Tensor          # (H, 3, 3) initial rotations base_R_obj
    t: torch.Tensor          # (H, 3) initial translations, m
    model: torch.Tensor      # (H,) int64 index into the SampleSet
    grid: torch.Tensor       # (H,) int64 index into the OccupancyGrids
    group: torch.Tensor      # (H,) int64 (proposal, model, seed) group, for pruning
    site: torch.Tensor | None = None   # (H,) int64 (proposal, seed) start: models compete there; None: the grid

    def __post_init__(self) -> None:
        if self.site is None:
            self.site = self.grid

    def __len__(self) -> int:
        return int(self.R.shape[0])


@dataclass
class Optimised:
    """Surviving hypotheses after the optimisation (rows of the input batch named by ``ids``)."""

    R: np.ndarray            # (H', 3, 3)
    t: np.ndarray            # (H', 3)
    fitness: np.ndarray      # (H',) with every point
    ids: np.ndarray          # (H',) row of the input batch
    seconds: float = 0.0
    point_lookups: int = 0
    pruned_at: list[tuple[int, np.ndarray]] = field(default_factory=list)  # (iteration, ids kept)


def _evaluate(grids: OccupancyGrids, samples: SampleSet, R: torch.Tensor, t: torch.Tensor, model: torch.Tensor,
              grid: torch.Tensor, n: int, chunk_points: int, grad: bool,
              ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """Fitness (H,), and when ``grad`` its gradients w.r.t. a left rotation increment and t."""
    H = R.shape[0]
    B = samples.points.shape[2]
    w = (samples.weights / n).repeat(n)  # (n·B,) point-major: point i's bands are adjacent
    per = max(1, chunk_points // (n * B))
    f_all, gw_all, gt_all = [], [], []
    for s in range(0, H, per):
        sl = slice(s, min(H, s + per))
        Q = samples.points[model[sl], :n].reshape(-1, n * B, 3)
        RQ = torch.bmm(Q, R[sl].transpose(1, 2))
        Y = RQ + t[sl, None, :]
        val, g = trilinear(grids, Y, grid[sl], grad=grad)
        if grids.floor_z is not None:
            # samples inside the table say nothing about the object (the table is matter there
            # whatever the pose): left in, the normal samples push every part up by a fraction
            # of a mm, and dropping only those lets a part sink into the table
            # a surface point and its normal samples are dropped together, by the surface
            # point's height: every way of treating them apart biases the pose
            zs = torch.bmm(samples.surface[model[sl], :n], R[sl, 2:3, :].transpose(1, 2))[..., 0] + t[sl, 2:3]
            drop = (zs < grids.floor_z[grid[sl]][:, None]).repeat_interleave(B, dim=1)
            wk = w.expand(Y.shape[0], -1).masked_fill(drop, 0.0)
        else:
            wk = w.expand(Y.shape[0], -1)
        f_all.append((val * wk).sum(-1))
        if grad:
            assert g is not None
            wg = g * wk[..., None]
            gt_all.append(wg.sum(1))
            gw_all.append(torch.linalg.cross(RQ, wg, dim=-1).sum(1))
    f = torch.cat(f_all)
    if not grad:
        return f, None, None
    return f, torch.cat(gw_all), torch.cat(gt_all)


def _stages(cfg: FitConfig, n_max: int) -> list[tuple[int, int, float | None]]:
    """[(end iteration, points per band, keep fraction after the stage or None)]."""
    its = cfg.iterations
    if not cfg.fast:
        return [(its, n_max, None)]
    out = []
    ends = [int(round(f * its)) for f in cfg.stage_iterations]
    for k, (end, n) in enumerate(zip(ends, cfg.coarse_points)):
        keep = cfg.keep_fraction[k] if k < len(cfg.keep_fraction) else None
        if 0 < end < its:
            out.append((end, min(n, n_max), keep))
    out.append((its, n_max, None))
    return out


def _prune(f: torch.Tensor, group: torch.Tensor, frac: float, keep_min: int) -> torch.Tensor:
    """Indices (into the current rows) of the fittest ``frac`` of each group (≥ keep_min)."""
    keep = []
    for g in torch.unique(group):
        rows = torch.nonzero(group == g).flatten()
        k = min(len(rows), max(keep_min, math.ceil(frac * len(rows))))
        keep.append(rows[torch.topk(f[rows], k).indices])
    return torch.sort(torch.cat(keep)).values


def _prune_models(f: torch.Tensor, rows: torch.Tensor, group: torch.Tensor, site: torch.Tensor,
                  gap: float, volume: torch.Tensor) -> torch.Tensor:
    """Drop the rows of groups whose best fitness trails the best at their site (a proposal's
    centre, or one of its seeds, where the models compete) by more than ``gap``, counting only the
    models at least as large as their own (``volume``: (rows,) each row's model's): a washer
    fitted to one face of an L bracket scores high, but says nothing against the bracket (a smaller
    model explains less), while a bigger model that fits better says the small one is sunk into it.
    """
    best_group = torch.full((int(group.max()) + 1,), -1e9, device=f.device).scatter_reduce(
        0, group, f, reduce="amax")
    beaten = _beaten_by_larger(best_group.cpu().numpy(), group.cpu().numpy(), site.cpu().numpy(),
                               volume.cpu().numpy(), gap)
    return rows[torch.as_tensor(~beaten[group[rows].cpu().numpy()], device=rows.device)]


def _beaten_by_larger(best: np.ndarray, group: np.ndarray, site: np.ndarray, volume: np.ndarray,
                      gap: float) -> np.ndarray:
    """(groups,) whether a group's best trails by more than ``gap`` the best of a group at its site
    whose model is at least as large (``best``: per group id; the others: per row)."""
    gids, first = np.unique(group, return_index=True)
    out = np.zeros(len(best), bool)
    g_site, g_vol, g_best = site[first], volume[first], best[gids]
    for s in np.unique(g_site):
        here = np.nonzero(g_site == s)[0]
        order = here[np.argsort(-g_vol[here], kind="stable")]
        top = -np.inf
        # groups by decreasing volume: the best so far is over the models at least as large
        # (ties of volume: the same model at one site is one group)
        for k in order:
            top = max(top, g_best[k])
            out[gids[k]] = g_best[k] < top - gap
    return out


def optimise_fast(grids: OccupancyGrids, samples: SampleSet, batch: Batch, cfg: FitConfig,
                  progress: Progress | None = None, prune: bool = True, prune_models: bool = True,
                  ) -> Optimised:
    """Adam with analytic gradients, coarse-to-fine points and pruning (see the module doc)."""
    t0 = time.perf_counter()
    R, t = batch.R.clone(), batch.t.clone()
    model, grid, group = batch.model, batch.grid, batch.group
    assert batch.site is not None
    site = batch.site
    ids = torch.arange(len(batch), device=R.device)
    m_w = torch.zeros_like(t)
    v_w = torch.zeros_like(t)
    m_t = torch.zeros_like(t)
    v_t = torch.zeros_like(t)
    b1, b2, eps = 0.9, 0.999, 1e-8
    lookups = 0
    pruned_at: list[tuple[int, np.ndarray]] = []
    alive = torch.ones(len(batch), dtype=torch.bool, device=R.device)
    it = 0
    B = samples.points.shape[2]
    stages = _stages(cfg, samples.n_points)
    last_start = stages[-2][0] if len(stages) > 1 else 0
    for end, n, keep in stages:
        while it < end:
            # the last stage anneals the step (cosine to final_lr_scale): a constant Adam step
            # of 1.4° rattles about the optimum where the fitness is flat (a socket screw's axis)
            scale = 1.0
            if end == cfg.iterations and cfg.final_lr_scale < 1.0 and end > last_start:
                x = (it - last_start) / (end - last_start)
                scale = cfg.final_lr_scale + (1 - cfg.final_lr_scale) * 0.5 * (1 + math.cos(math.pi * x))
            f, gw, gt = _evaluate(grids, samples, R, t, model, grid, n, cfg.chunk_points, grad=True)
            assert gw is not None and gt is not None
            lookups += R.shape[0] * n * B
            it += 1
            # Adam ascent on both tangents
            m_w.mul_(b1).add_(gw, alpha=1 - b1)
            v_w.mul_(b2).addcmul_(gw, gw, value=1 - b2)
            m_t.mul_(b1).add_(gt, alpha=1 - b1)
            v_t.mul_(b2).addcmul_(gt, gt, value=1 - b2)
            c1, c2 = 1 - b1 ** it, 1 - b2 ** it
            step_w = scale * cfg.lr_rotation * (m_w / c1) / ((v_w / c2).sqrt() + eps)
            step_t = scale * cfg.lr_translation * (m_t / c1) / ((v_t / c2).sqrt() + eps)
            R = rotvec_to_matrix(step_w) @ R
            t = t + step_t
            if progress is not None and it % 20 == 0:
                progress("fit", it / cfg.iterations)
        if keep is not None and it < cfg.iterations:
            # the pruning decision among the (virtual) survivors; with prune=False it is only
            # recorded, so a run can check that its winner would have survived: hypotheses are
            # independent, so a surviving winner ends where it ends without pruning
            f, _, _ = _evaluate(grids, samples, R, t, model, grid, n, cfg.chunk_points, grad=False)
            sub = torch.nonzero(alive).flatten()
            rows = _prune(f[sub], group[sub], keep, cfg.keep_min)
            if not pruned_at and prune_models:
                rows = _prune_models(f[sub], rows, group[sub], site[sub], cfg.model_gap,
                                     samples.volumes[model[sub]])
            rows = sub[rows]
            if prune:
                R, t, model, grid, group, ids = R[rows], t[rows], model[rows], grid[rows], group[rows], ids[rows]
                site = site[rows]
                m_w, v_w, m_t, v_t = m_w[rows], v_w[rows], m_t[rows], v_t[rows]
                alive = torch.ones(len(rows), dtype=torch.bool, device=R.device)
            else:
                alive = torch.zeros_like(alive)
                alive[rows] = True
            pruned_at.append((it, ids[alive].cpu().numpy()))
    # re-orthonormalise (float32 products drift slowly) and score with every point
    U, _, Vh = torch.linalg.svd(R)
    R = U @ Vh
    f, _, _ = _evaluate(grids, samples, R, t, model, grid, samples.n_points, cfg.chunk_points, grad=False)
    return Optimised(R.cpu().double().numpy(), t.cpu().double().numpy(), f.cpu().double().numpy(),
                     ids.cpu().numpy(), time.perf_counter() - t0, lookups, pruned_at)


def optimise_plain(grids: OccupancyGrids, samples: SampleSet, batch: Batch, cfg: FitConfig,
                   progress: Progress | None = None) -> Optimised:
    """The baseline: autograd through the lookups, torch Adam, every point, every hypothesis."""
    t0 = time.perf_counter()
    R0 = batch.R.clone()
    omega = torch.zeros_like(batch.t, requires_grad=True)
    t = batch.t.clone().requires_grad_(True)
    opt = torch.optim.Adam([{"params": [omega], "lr": cfg.lr_rotation},
                            {"params": [t], "lr": cfg.lr_translation}], maximize=True)
    n = samples.n_points
    B = samples.points.shape[2]
    w = (samples.weights / n).repeat(n)
    Q = samples.points[batch.model, :n].reshape(-1, n * B, 3)
    for it in range(cfg.iterations):
        opt.zero_grad(set_to_none=True)
        R = rotvec_to_matrix(omega) @ R0
        Y = torch.bmm(Q, R.transpose(1, 2)) + t[:, None, :]
        val, _ = trilinear(grids, Y, batch.grid, grad=False)
        if grids.floor_z is not None:
            zs = torch.bmm(samples.surface[batch.model], R[:, 2:3, :].transpose(1, 2))[..., 0] + t[:, 2:3]
            drop = (zs < grids.floor_z[batch.grid][:, None]).repeat_interleave(B, dim=1)
            f = (val * w.expand(Y.shape[0], -1).masked_fill(drop.detach(), 0.0)).sum(-1)
        else:
            f = val @ w
        f.sum().backward()
        opt.step()
        if progress is not None and (it + 1) % 20 == 0:
            progress("fit", (it + 1) / cfg.iterations)
    with torch.no_grad():
        R = rotvec_to_matrix(omega) @ R0
        U, _, Vh = torch.linalg.svd(R)
        R = U @ Vh
        f, _, _ = _evaluate(grids, samples, R, t, batch.model, batch.grid, n, cfg.chunk_points, grad=False)
    return Optimised(R.cpu().double().numpy(), t.detach().cpu().double().numpy(), f.cpu().double().numpy(),
                     np.arange(len(batch)), time.perf_counter() - t0, cfg.iterations * len(batch) * n * B)


def optimise(grids: OccupancyGrids, samples: SampleSet, batch: Batch, cfg: FitConfig,
             progress: Progress | None = None) -> Optimised:
    """The configured optimiser (fast unless ``cfg.fast`` is False)."""
    if cfg.fast:
        return optimise_fast(grids, samples, batch, cfg, progress, prune=cfg.prune, prune_models=cfg.prune)
    return optimise_plain(grids, samples, batch, cfg, progress)


# ---------------------------------------------------------------------------------------------
# the pipeline's entry point


def plausible_models(models: list, proposal: object, factor: float = 1.15, slack: float = 0.004) -> list[int]:
    """Indices of the models that can fit a proposal: no model much bigger than its cluster
    (the cluster's diagonal; slack for the occupancy threshold eating thin edges)."""
    ext = np.asarray(getattr(proposal, "extent", np.zeros(3)), float)
    if not np.any(ext > 0):
        return list(range(len(models)))
    size = float(np.linalg.norm(ext))
    return [k for k, m in enumerate(models) if m.diameter <= factor * size + slack]


def seeds_for(model, starts: np.ndarray, extent: np.ndarray, cfg: FitConfig) -> list[int]:
    """Which of a proposal's ``starts`` (its centre, then its cluster's seeds) a model starts at.

    Always the centre (row 0). A model smaller than the cluster but not much smaller (diameter
    between ``seed_model_ratio`` × the cluster's diagonal: the cluster holds more than this part,
    or the part lies off its centre) also starts at the seeds that are farther than
    ``seed_spacing`` × its diameter from the centre and from each other: two starts that close
    end in one optimum.
    """
    keep = [0]
    diag = float(np.linalg.norm(np.asarray(extent, float)))
    lo, hi = cfg.seed_model_ratio
    if len(starts) < 2 or cfg.cluster_seeds < 2 or not lo * diag <= model.diameter < hi * diag:
        return keep
    gap = cfg.seed_spacing * model.diameter
    for j in range(1, len(starts)):
        if np.linalg.norm(starts[keep] - starts[j], axis=1).min() > gap:
            keep.append(j)
    return keep


def _bands_for(density_field, cfg: FitConfig) -> FitConfig:
    """The band offsets for this field: ``trained_field_bands`` for a trained fitngp field.

    A trained field's surface is soft (occupancy ~0.35 on the true surface, ~0.6 at 1 mm inside,
    ~0.1 at 1 mm outside on the default scene): with the paper's bands (surface, +5 mm) a model
    smaller than the object scores higher sunk into the matter (an M8x25 bolt in an M8x30's place,
    or in a socket screw's), while inside-minus-outside at ±1 mm ranks the true model first.
    """
    from dataclasses import replace

    from fitngp.fitting.field import Field

    base = getattr(density_field, "base", density_field)   # a field with parts explained away (residual.py)
    if isinstance(base, Field) and len(cfg.trained_field_bands) == 2:
        return replace(cfg, delta_in=float(cfg.trained_field_bands[0]), delta_n=float(cfg.trained_field_bands[1]))
    return cfg


def fit_objects(density_field, catalogue, proposals: list, config: FitConfig | None = None,
                progress: Progress | None = None, table_z: float | None = None,
                report: dict | None = None, views=None) -> list:
    """Fit the catalogue's models to a density field at the proposals: the fitted instances.

    ``density_field``: any :class:`~fitngp.fitting.density.DensityField` (its device is used);
    ``catalogue``: a :class:`~fitngp.fitting.catalogue.Catalogue` (with expected counts) or a
    list of :class:`~fitngp.fitting.models.ObjectModel`; ``proposals``: objects with ``centre``
    (3,) m and optionally ``extent``; ``table_z``: the table plane (samples under it are
    ignored), or None. Every catalogue model that fits a proposal's size is tried there; all
    hypotheses of all proposals and models are optimised as ONE batch; the fitness, the
    symmetry-aware NMS and the expected counts decide which object is where. Proposals that
    nothing explains (best fitness under ``config.min_fitness``) are listed in ``report``
    ("unexplained"), not forced. ``views``: the captured images at the field's refined poses
    (:class:`~fitngp.fitting.spin_views.PosedViews`): each result's spin is then also read from
    them (``config.spin_views``). Returns :class:`~fitngp.fitting.results.FitResult`s, fittest
    first.
    """
    from fitngp.fitting.bake import bake_occupancy_boxes, proposal_boxes
    from fitngp.fitting.fitness import beta_length
    from fitngp.fitting.hypotheses import resting_hypotheses, rotation_hypotheses, symmetric_hypotheses
    from fitngp.fitting.results import Candidate

    cfg = _bands_for(density_field, config or FitConfig())
    t_start = time.perf_counter()
    if hasattr(catalogue, "entries"):
        models = catalogue.models
        counts = [e.count for e in catalogue.entries]
    else:
        models = list(catalogue)
        counts = [None] * len(models)
    if not models:
        raise ValueError("fit_objects: the catalogue is empty")
    report = report if report is not None else {}
    report.update({"proposals": len(proposals), "results": 0, "unexplained": [], "seconds": {}})
    if not proposals:
        return []
    dev = density_field.device if cfg.device == "auto" else torch.device(cfg.device)
    samples = SampleSet.build(models, cfg, dev)
    centres = np.stack([np.asarray(p.centre, float) for p in proposals])
    extents = np.stack([np.asarray(getattr(p, "extent", np.zeros(3)), float) for p in proposals])
    if progress:
        progress("bake", 0.0)
    floor = None if table_z is None or cfg.table_mask_m < 0 else table_z + cfg.table_mask_m
    # one box per proposal: its cluster plus the normal band and some slack (a cube of the
    # largest model where the proposal has no extent); 4x less memory than a common cube, and
    # the random gathers stay in cache
    lo, hi = proposal_boxes(centres, extents, max(m.radius for m in models),
                            cfg.delta_s + cfg.delta_n + cfg.box_slack_m,
                            None if table_z is None else table_z - cfg.voxel_m * 2)
    grids = bake_occupancy_boxes(density_field, lo, hi, cfg.voxel_m, beta_length(cfg), device=dev, floor_z=floor)
    t_bake = time.perf_counter()
    # each model's rotations: the even set over SO(3), thinned by its symmetry to the same
    # covering radius (a hex bolt's 216 are 36 distinct poses: hypotheses.symmetric_hypotheses)
    R_of = [torch.as_tensor(symmetric_hypotheses(cfg.hypotheses, m.symmetry) if cfg.symmetric_hypotheses
                            else rotation_hypotheses(cfg.hypotheses), dtype=torch.float32, device=dev)
            for m in models]
    Rs: list[torch.Tensor] = []
    ts: list[torch.Tensor] = []
    ms: list[torch.Tensor] = []
    gs: list[torch.Tensor] = []
    grs: list[torch.Tensor] = []
    ss: list[torch.Tensor] = []
    group = 0
    site0 = 0

    def add(R: torch.Tensor, t: torch.Tensor, k: int, p: int, site: int) -> None:
        # one group of hypotheses: rotations R (H, 3, 3) at translations t (H, 3) of model k
        nonlocal group
        H = int(R.shape[0])
        Rs.append(R)
        ts.append(t)
        for out, v in ((ms, k), (gs, p), (grs, group), (ss, site)):
            out.append(torch.full((H,), v, dtype=torch.int64, device=dev))
        group += 1

    for p, prop in enumerate(proposals):
        starts = np.concatenate([centres[p][None], np.asarray(getattr(prop, "seeds", np.zeros((0, 3))),
                                                              float).reshape(-1, 3)])
        for k in plausible_models(models, prop):
            mk = models[k]
            resting = table_z is not None and (mk.diameter >= cfg.resting_min_diameter_m or mk.symmetry.continuous)
            for j in seeds_for(mk, starts, extents[p], cfg):
                add(R_of[k], torch.as_tensor(starts[j], dtype=torch.float32, device=dev).expand(len(R_of[k]), 3),
                    k, p, site0 + j)
                if resting:
                    # a large model's resting poses on the table, turned about the vertical
                    Rr, o = resting_hypotheses(mk, cfg.resting_yaw_sweep_m, cfg.resting_min_probability)
                    add(torch.as_tensor(Rr, dtype=torch.float32, device=dev),
                        torch.as_tensor(np.array([starts[j][0], starts[j][1], table_z]) + o, dtype=torch.float32,
                                        device=dev), k, p, site0 + j)
        site0 += len(starts)
    too_small = [p for p, prop in enumerate(proposals) if not plausible_models(models, prop)]
    report["unexplained"] = [{"proposal": p, "centre_m": [float(v) for v in centres[p]],
                              "best_model": None, "best_fitness": None, "why": "no model fits its size"}
                             for p in too_small]
    if not Rs:
        return []
    batch = Batch(torch.cat(Rs), torch.cat(ts).contiguous(), torch.cat(ms), torch.cat(gs), torch.cat(grs),
                  torch.cat(ss))
    res = optimise(grids, samples, batch, cfg, progress)
    report["bake_mb"] = round(grids.nbytes / 2**20, 1)
    del grids
    t_polish = time.perf_counter()
    if cfg.fast and cfg.polish_iterations > 0 and cfg.polish_voxel_m < cfg.voxel_m:
        res = _polish(density_field, res, batch, lo, hi, samples, cfg, dev, floor)
    t_polish = time.perf_counter() - t_polish
    m_idx = batch.model.cpu().numpy()[res.ids]
    p_idx = batch.grid.cpu().numpy()[res.ids]
    cands = [Candidate(int(m_idx[k]), make_pose(res.R[k], res.t[k]), float(res.fitness[k]), int(p_idx[k]),
                       models[int(m_idx[k])], int(res.ids[k]))
             for k in range(len(res.ids))]
    if res.pruned_at:
        report["survivors"] = res.pruned_at[-1][1]  # batch rows the pruning keeps to the end
    t_clutter = time.perf_counter()
    if cfg.clutter_weight > 0 and cands:   # off, every clutter stays 0: no ranking, no limit
        from fitngp.fitting.clutter import clutter

        cl = clutter(density_field, models, np.array([c.model_index for c in cands]), np.stack([c.T for c in cands]),
                     cfg, None if table_z is None else table_z + cfg.table_clearance_m)
        for c, u in zip(cands, cl):
            c.clutter = float(u)
    t_clutter = time.perf_counter() - t_clutter
    names = [m.name for m in models]
    results, unexplained = _select(cands, names, counts, cfg)
    if cfg.clutter_weight > 0 and cfg.clutter_beside_rounds > 0 and results:
        t0 = time.perf_counter()
        results, unexplained = _select_beside(density_field, cands, results, unexplained, names, counts, cfg,
                                              None if table_z is None else table_z + cfg.table_clearance_m)
        t_clutter += time.perf_counter() - t0
    # no phantoms: a cluster much larger than what was fitted in it is something else (a nut
    # "found" inside an unknown block scores 0.7: the fitness alone does not say so)
    withdrawn = []
    for p, prop in enumerate(proposals):
        vol = float(getattr(prop, "volume_mm3", 0.0) or 0.0)
        mine = [r for r in results if r.proposal == p]
        if vol <= 0 or not mine:
            continue
        explained = sum(models[r.model_index].volume_mm3 + cfg.volume_blur_m * 1e3 * models[r.model_index].area_mm2
                        for r in mine)
        if vol > cfg.max_volume_ratio * explained + 30.0:
            withdrawn.append({"proposal": p, "centre_m": [float(v) for v in centres[p]],
                              "best_model": mine[0].model, "best_fitness": round(mine[0].fitness, 4),
                              "why": f"cluster of {vol:.0f} mm³, the fitted {', '.join(r.model for r in mine)} "
                                     f"explain {explained:.0f} mm³"
                                     + (f" (their surfaces grown by fit.volume_blur_m, {cfg.volume_blur_m * 1e3:g} mm)"
                                        if cfg.volume_blur_m > 0 else "")})
            results = [r for r in results if r.proposal != p]
    if cfg.min_coverage > 0 and results:
        results, gone = _withdraw_uncovered(density_field, results, proposals, centres, extents, models, cfg,
                                            None if table_z is None else table_z + cfg.clutter_gap_m)
        withdrawn += gone
    if cfg.fallback_min_fitness > 0:
        results = _fallback(cands, results, proposals, models, counts, cfg, report)
    t_spin = time.perf_counter()
    if cfg.spin_refine:
        from fitngp.fitting.spin import refine_spin

        spin_floor = None if table_z is None else table_z + cfg.table_clearance_m
        report["spin_deg"] = {}
        for r in results:
            # the fitness and margin stay those of the optimised pose: the turn changes the
            # whole-model fitness by ~1e-4 (that flatness is why the spin is refined apart)
            r.base_T_obj, turn = refine_spin(density_field, models[r.model_index], r.base_T_obj, cfg, spin_floor)
            report["spin_deg"][r.name] = None if turn is None else round(turn, 2)
            if not models[r.model_index].symmetry.continuous:
                r.spin_observable = turn is not None
                r.spin_from = "field" if turn is not None else ""
    t_spin = time.perf_counter() - t_spin
    t_views = time.perf_counter()
    if cfg.spin_views and views is not None:
        from fitngp.fitting.spin_views import refine_spin_views

        report["spin_views"] = {}
        for r in results:
            m = models[r.model_index]
            if m.symmetry.continuous:
                continue
            # the views see finer than the field (a 6 mm hex socket): where they see the spin
            # they have the last word (docs/fit.md: 43 instances, field then views)
            others = _others(results, models, r)
            # a spin the field already read needs only a window about it (the whole period where
            # the optimum lies at its edge): 5 coarse spins instead of 13
            window = cfg.spin_views_window_deg if r.spin_from == "field" and cfg.spin_views_window_deg > 0 else None
            T, turn, info = refine_spin_views(views, m, r.base_T_obj, cfg, others, window_deg=window)
            report["spin_views"][r.name] = {"turn_deg": None if turn is None else round(turn, 2), **info}
            if turn is not None:
                r.base_T_obj = T
                r.spin_observable = True
                r.spin_from = "views"
        if cfg.views_model_margin > 0:
            results = _models_from_views(views, results, models, counts, cfg, report)
        if cfg.views_flip_margin > 0:
            results = _flips_from_views(density_field, views, results, models, cfg, report)
    t_views = time.perf_counter() - t_views
    if cfg.settle_tilt_deg > 0 and table_z is not None:
        # last: the spin and the sense are read on the fitted pose, and settling keeps both (settled
        # before the spin as well, the realistic suite's rotation median went 1.58 to 1.81 deg)
        from fitngp.fitting.settle import settle_results

        report["settled"] = settle_results(results, models, table_z, cfg)
    report["results"] = len(results)
    report["hypotheses"] = len(batch)
    report["groups"] = group
    report["point_lookups"] = res.point_lookups
    left = [{"proposal": c.proposal, "centre_m": [float(v) for v in centres[c.proposal]],
             "best_model": models[c.model_index].name, "best_fitness": round(c.fitness, 4),
             **({"why": f"the fittest, {models[c.model_index].name}, leaves the matter about it unexplained "
                        f"(clutter {c.clutter:.2f} > fit.max_clutter {cfg.max_clutter:g}): something else is there"}
                if c.fitness >= cfg.min_fitness and c.clutter > cfg.max_clutter else {})}
            for c in unexplained] + withdrawn
    rescued = {f["proposal"] for f in report.get("fallback", [])}   # clusters the volume fallback explained
    report["unexplained"] += [u for u in left if u["proposal"] not in rescued]
    report["seconds"] = {"bake": t_bake - t_start, "optimise": res.seconds - t_polish, "polish": t_polish,
                         "clutter": t_clutter, "spin": t_spin, "spin_views": t_views,
                         "total": time.perf_counter() - t_start}
    if progress:
        progress("fit", 1.0)
    return results


def _withdraw_uncovered(density_field, results: list, proposals: list, centres: np.ndarray, extents: np.ndarray,
                        models: list, cfg: FitConfig, floor_z: float | None) -> tuple[list, list[dict]]:
    """(the results kept, the proposals withdrawn for the report): where the accepted parts explain
    less than ``cfg.min_coverage`` of the matter in a proposal's box
    (:func:`~fitngp.fitting.clutter.cluster_coverage`; every accepted part counts, a neighbour's
    too), that proposal's results are withdrawn: they fit a piece of something the catalogue
    does not hold (a socket screw on one end of a hex key)."""
    from fitngp.fitting.clutter import cluster_coverage

    placed = [(models[r.model_index], r.base_T_obj) for r in results]
    gone = []
    for p in sorted({r.proposal for r in results}):
        cov = cluster_coverage(density_field, centres[p], extents[p], placed, cfg, floor_z)
        if cov is None or cov >= cfg.min_coverage:
            continue
        mine = [r for r in results if r.proposal == p]
        gone.append({"proposal": p, "centre_m": [float(v) for v in centres[p]], "best_model": mine[0].model,
                     "best_fitness": round(mine[0].fitness, 4),
                     "why": f"the fitted {', '.join(r.model for r in mine)} explain {100 * cov:.0f} % of the "
                            f"cluster's matter (fit.min_coverage {cfg.min_coverage:g}): the rest is something else"})
    drop = {g["proposal"] for g in gone}
    return [r for r in results if r.proposal not in drop], gone


def _select(cands: list, names: list[str], counts: list, cfg: FitConfig) -> tuple[list, list]:
    """:func:`~fitngp.fitting.results.select` with the fit's thresholds from ``cfg``."""
    from fitngp.fitting.results import select

    return select(cands, names, counts, cfg.min_fitness, cfg.nms_translation_m, cfg.nms_rotation_deg,
                  cfg.nms_overlap, cfg.clutter_weight, cfg.max_clutter, (cfg.small_model_m, cfg.small_min_fitness))


def _select_beside(density_field, cands: list, results: list, unexplained: list, names: list[str], counts: list,
                   cfg: FitConfig, floor_z: float | None) -> tuple[list, list]:
    """The selection again, with the clutter of the candidates beside accepted parts counted
    without the matter those parts explain (:func:`~fitngp.fitting.clutter.clutter_beside`): two
    touching parts fill each other's shells. Only candidates of at least ``beside_min_mm3`` count
    their neighbours, and only those at most 1 / ``beside_volume_ratio`` times their volume. Up to
    ``clutter_beside_rounds`` rounds, until the accepted set stays the same; a candidate's clutter
    never rises above its own."""
    from fitngp.fitting.clutter import clutter_beside
    from fitngp.fitting.results import overlaps

    alone = [c.clutter for c in cands]
    by_id = {c.hypothesis: c for c in cands}
    for _ in range(cfg.clutter_beside_rounds):
        accepted = [by_id[r.hypothesis] for r in results]
        taken = {r.hypothesis for r in results}
        for k, c in enumerate(cands):
            c.clutter = alone[k]
            if c.fitness < cfg.min_fitness or alone[k] <= 0.5 * cfg.max_clutter or c.hypothesis in taken:
                continue
            reach = [0.5 * (a.diameter + c.diameter) + cfg.clutter_margin_m for a in accepted]
            # parts of a size: a model far smaller than its neighbour (an M3 nut on an L bracket's
            # face) finds a patch of the neighbour's surface to sit on anywhere, and a tiny one (two
            # M3 nuts side by side in one speck of fog) a patch of anything
            beside = [(a.model, a.T) for a, d in zip(accepted, reach)
                      if np.linalg.norm(a.T[:3, 3] - c.T[:3, 3]) < d
                      and c.model.volume_mm3 >= max(cfg.beside_min_mm3,
                                                    cfg.beside_volume_ratio * a.model.volume_mm3)
                      and not overlaps(c, a, cfg.nms_overlap)]
            if beside:
                c.clutter = min(alone[k], clutter_beside(density_field, c.model, c.T, beside, cfg, floor_z))
        again, unexplained = _select(cands, names, counts, cfg)
        same = [r.hypothesis for r in again] == [r.hypothesis for r in results]
        results = again
        if same:
            break
    return results, unexplained


def _fallback(cands: list, results: list, proposals: list, models: list, counts: list, cfg: FitConfig,
              report: dict) -> list:
    """Clusters that nothing explains get the fittest model of their own size.

    On a field where a part is poorly reconstructed (bright metal, a dark plastic) the right
    model's fitness can stay under ``min_fitness`` while a much smaller model sunk into the densest
    matter scores higher, and the volume check then withdraws that (its cluster is far larger than
    it): the cluster ends unexplained although one catalogue model has its volume. Here each such
    cluster takes, from its own candidates whose model volume matches the cluster's within
    ``max_volume_ratio`` either way, the fittest that reaches ``fallback_min_fitness`` and overlaps no
    accepted object (the same NMS and expected counts). Marked ``model_from: "volume"``."""
    from fitngp.fitting.results import overlaps, select

    taken = {r.proposal for r in results}
    accepted = [c for c in cands if any(c.proposal == r.proposal and c.hypothesis == r.hypothesis for r in results)]
    used = [sum(r.model_index == k for r in results) for k in range(len(models))]
    left = [None if n is None else max(n - u, 0) for n, u in zip(counts, used)]
    pool = []
    for c in cands:
        vol = float(getattr(proposals[c.proposal], "volume_mm3", 0.0) or 0.0)
        mv = float(c.model.volume_mm3)
        if (c.proposal in taken or vol <= 0 or c.fitness < cfg.fallback_min_fitness
                or vol > cfg.max_volume_ratio * mv + 30.0 or mv > cfg.max_volume_ratio * vol + 30.0):
            continue
        if any(overlaps(c, a, cfg.nms_overlap) for a in accepted):
            continue
        pool.append(c)
    if not pool:
        return results
    extra, _ = select(pool, [m.name for m in models], left, cfg.fallback_min_fitness, cfg.nms_translation_m,
                      cfg.nms_rotation_deg, cfg.nms_overlap, cfg.clutter_weight,
                      cfg.max_clutter)
    seq = {m.name: sum(r.model == m.name for r in results) for m in models}
    for r in extra:
        seq[r.model] += 1
        r.name = f"{r.model}_{seq[r.model]}"
        r.model_from = "volume"
    report["fallback"] = [{"proposal": r.proposal, "model": r.model, "fitness": round(r.fitness, 4)} for r in extra]
    return results + extra


def _others(results: list, models: list, r) -> list:
    """(mesh, base_T_obj) of every result but ``r``: what may hide ``r`` in a view."""
    return [(models[o.model_index].mesh, o.base_T_obj) for o in results if o is not r]


def _models_from_views(views, results: list, models: list, counts: list, cfg: FitConfig, report: dict) -> list:
    """Where the field cannot tell a result's model from its runner-up's (margin under
    ``views_model_margin``: an M8x25 socket screw and an M8x25 hex bolt lying down), score both on
    the same crops of the captured views (:func:`~fitngp.fitting.spin_views.compare_models`) and
    keep the one that explains them better by ``views_model_gain``. Names are renumbered."""
    from fitngp.fitting.results import Candidate, overlaps, renumber
    from fitngp.fitting.spin_views import compare_models, refine_spin_views

    decided = report.setdefault("model_from_views", {})
    for r in results:
        if r.runner_up_T is None or r.runner_up_model < 0 or r.margin >= cfg.views_model_margin:
            continue
        mb = models[r.runner_up_model]
        cap = counts[r.runner_up_model]
        if cap is not None and sum(o.model_index == r.runner_up_model for o in results) >= cap:
            continue
        # never onto another result's place (the runner-up can be a model already fitted next door)
        if any(o is not r and overlaps(Candidate(r.runner_up_model, r.runner_up_T, 0.0, -1, mb),
                                       Candidate(o.model_index, o.base_T_obj, 0.0, -1, models[o.model_index]),
                                       cfg.nms_overlap) for o in results):
            continue
        others = _others(results, models, r)
        Tb, turn_b = r.runner_up_T, None
        if not mb.symmetry.continuous:
            Tb, turn_b, _ = refine_spin_views(views, mb, Tb, cfg, others)
        sa, sb, n = compare_models(views, (models[r.model_index], r.base_T_obj), (mb, Tb), cfg, others)
        entry = {"fitted": r.model, "runner_up": mb.name, "margin": round(r.margin, 5), "views": n,
                 "score": None if np.isnan(sa) else round(sa, 5),
                 "runner_up_score": None if np.isnan(sb) else round(sb, 5), "switched": False}
        if not np.isnan(sa) and sb < sa * (1.0 - cfg.views_model_gain):
            entry["switched"] = True
            r.runner_up, r.model, r.model_index = r.model, mb.name, r.runner_up_model
            r.base_T_obj, r.symmetry = Tb, mb.symmetry
            # the runner-up's fitness; the margin stays the field's (small)
            r.fitness = r.runner_up_fitness if r.runner_up_fitness is not None else r.fitness - r.margin
            r.spin_observable = None if mb.symmetry.continuous else turn_b is not None
            r.spin_from = "views" if turn_b is not None else ""
            r.model_from = "views"
            r.runner_up_model, r.runner_up_T = -1, None
        decided[r.name] = entry
    return renumber(results)


def _half_turns(symmetry) -> list[np.ndarray]:
    """The half-turns (3×3, about the model's origin) that the model's symmetry does not contain:
    the part turned over. One about x for a part with an axis but no flip (a pulley's flange
    below or above, a knob's grip), three about the box's axes for a part without symmetry."""
    if symmetry.has_flip:
        return []
    if symmetry.kind == "none":
        return [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    return [np.diag([1.0, -1.0, -1.0])]


def _flips_from_views(density_field, views, results: list, models: list, cfg: FitConfig, report: dict) -> list:
    """Where the field barely tells a part from the same part turned over (fitness of the turned pose
    within ``views_flip_margin`` of the result's, both read from the field itself), score both on
    the same crops of the captured views (:func:`~fitngp.fitting.spin_views.compare_models`; a
    turned part with a spin has it read from the views first) and keep the turned one where it
    explains them better by ``views_flip_gain``. The turn is about the model's origin, the middle
    of its extent: the part's envelope stays where the field put it."""
    from fitngp.fitting.fitness import fitness_direct
    from fitngp.fitting.spin_views import compare_models, refine_spin_views

    decided = report.setdefault("flip_from_views", {})
    for r in results:
        m = models[r.model_index]
        turns = _half_turns(m.symmetry)
        if not turns:
            continue
        T0 = np.asarray(r.base_T_obj, float)
        turned = np.stack([T0 @ make_pose(F, np.zeros(3)) for F in turns])
        f = fitness_direct(density_field, m, np.concatenate([T0[None], turned]), cfg)
        entry: dict = {"fitness": round(float(f[0]), 4), "turned_fitness": [round(float(v), 4) for v in f[1:]],
                       "switched": False}
        close = [k for k in range(len(turns)) if f[1 + k] >= f[0] - cfg.views_flip_margin]
        others = _others(results, models, r) if close else []
        # each turn against the fitted pose on its own crops (they hold both): the best relative gain wins
        best, best_T, best_ratio = None, None, 1.0 - cfg.views_flip_gain
        for k in close:
            Tb = turned[k]
            if not m.symmetry.continuous and m.symmetry.kind != "none":
                Tb, _, _ = refine_spin_views(views, m, Tb, cfg, others)
            sa, sb, n = compare_models(views, (m, T0), (m, Tb), cfg, others)
            entry.setdefault("scores", []).append({"turn": k, "views": n,
                                                   "score": None if np.isnan(sa) else round(sa, 5),
                                                   "turned_score": None if np.isnan(sb) else round(sb, 5)})
            if not np.isnan(sa) and sb < sa * best_ratio:
                best, best_T, best_ratio = k, Tb, sb / sa
        if best is not None:
            r.base_T_obj = best_T
            r.extra["turned_over_by_views"] = True
            entry["switched"] = True
            entry["turn"] = best
        decided[r.name] = entry
    return results


def _polish(density_field, res: Optimised, batch: Batch, lo: np.ndarray, hi: np.ndarray, samples: SampleSet,
            cfg: FitConfig, dev: torch.device, floor: float | None) -> Optimised:
    """The fittest ``polish_keep`` hypotheses of every group that can still win its site (its
    proposal's centre or a seed; best within ``polish_gap`` of the site's best), refined together
    in one batch on a finer bake of a tight box around each proposal's polished hypotheses (their
    band samples plus the room a polish can move them). Groups farther behind keep their best hypothesis unpolished
    (the runner-up that sets a result's margin)."""
    from dataclasses import replace

    from fitngp.fitting.bake import bake_occupancy_boxes, shell_mask
    from fitngp.fitting.fitness import beta_length

    t0 = time.perf_counter()
    pcfg = replace(cfg, iterations=cfg.polish_iterations, stage_iterations=(), coarse_points=(),
                   keep_fraction=(), lr_rotation=cfg.lr_rotation * cfg.polish_lr_scale,
                   lr_translation=cfg.lr_translation * cfg.polish_lr_scale, prune=False)
    groups = batch.group.cpu().numpy()[res.ids]
    grids_of = batch.grid.cpu().numpy()[res.ids]
    assert batch.site is not None
    sites_of = batch.site.cpu().numpy()[res.ids]
    models_of = batch.model.cpu().numpy()[res.ids]
    rows: list[int] = []
    kept: list[int] = []
    for p in np.unique(sites_of):
        here = np.nonzero(sites_of == p)[0]
        best = res.fitness[here].max()
        for g in np.unique(groups[here]):
            r = np.nonzero(groups == g)[0]
            order = r[np.argsort(-res.fitness[r])]
            if res.fitness[order[0]] >= best - cfg.polish_gap:
                rows.extend(order[:cfg.polish_keep].tolist())
            else:
                kept.append(int(order[0]))
    rows_a = np.asarray(rows)
    # one fine box per proposal: where the polished hypotheses' band samples are, grown by the
    # room a polish needs (it moves a pose by tenths of a mm) and the zero layer of cells at the
    # box's edge; a few times fewer nodes than the proposal's box (the fine bake was most of the
    # polish's time)
    pts = samples.points.cpu().numpy()
    props = np.unique(grids_of[rows_a])
    grow = cfg.polish_margin_m + 2 * cfg.polish_voxel_m
    flo: list[np.ndarray] = []
    fhi: list[np.ndarray] = []
    masks: list[np.ndarray] = []
    for p in props:
        mine = rows_a[grids_of[rows_a] == p]
        Y = np.concatenate([pts[models_of[k]].reshape(-1, 3) @ res.R[k].T + res.t[k] for k in mine])
        flo.append(np.maximum(Y.min(0) - grow, lo[p]))
        fhi.append(np.minimum(Y.max(0) + grow, hi[p]))
        # within the box only the shell around those samples is queried (~4x fewer nodes again)
        masks.append(shell_mask(Y, flo[-1], fhi[-1], cfg.polish_voxel_m, cfg.polish_margin_m))
    fine = bake_occupancy_boxes(density_field, np.array(flo), np.array(fhi), cfg.polish_voxel_m, beta_length(cfg),
                                device=dev, floor_z=floor, masks=masks)
    slot = {int(p): k for k, p in enumerate(props)}
    ids = torch.as_tensor(res.ids[rows_a], device=dev)
    sub = Batch(torch.as_tensor(res.R[rows_a], dtype=torch.float32, device=dev),
                torch.as_tensor(res.t[rows_a], dtype=torch.float32, device=dev), batch.model[ids],
                torch.as_tensor([slot[int(p)] for p in grids_of[rows_a]], dtype=torch.int64, device=dev),
                batch.group[ids], batch.site[ids])
    out = optimise_fast(fine, samples, sub, pcfg, prune=False, prune_models=False)
    del fine
    k_a = np.asarray(kept, dtype=np.int64)
    return Optimised(np.concatenate([out.R, res.R[k_a]]), np.concatenate([out.t, res.t[k_a]]),
                     np.concatenate([out.fitness, res.fitness[k_a]]), np.concatenate([res.ids[rows_a], res.ids[k_a]]),
                     res.seconds + time.perf_counter() - t0, res.point_lookups + out.point_lookups, res.pruned_at)


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T
