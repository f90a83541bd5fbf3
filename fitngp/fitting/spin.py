"""The spin of a fitted part about its symmetry axis, from the features that see it.

A socket screw, a hex bolt or a nut is a body of revolution except for a few faces (a 6 mm hex
socket: 4% of the screw's surface). Under a small turn ``θ`` about the model's z a surface point
``p`` with outward normal ``n`` moves along its normal by ``θ · n·(e_z × p)``: zero on every
cylinder, cone and disc. In the Fit-NGP fitness (a mean over uniform surface samples) those
points add nothing to the spin's signal but all of their noise (a trained field's ripples, a
baked grid's staircase), so the spin optimum of the whole-model fitness is flat and wanders
(1e-4 over ±4° on the ideal density, 10° off on a trained field; docs/fit.md).

:func:`refine_spin` therefore reads the spin from the *spin-sensitive* surface only: dense
samples of the model surface (``spin_points``) whose lever ``|n·(e_z × p)|`` exceeds
``spin_min_lever_m`` and whose own surface is clear of the rest of the model along the normal.
A spin error ``δ`` puts the field's surface at ``−δ · lever_i`` along point i's normal (plus a
common offset ``e``: the field's own edge, +0.6 mm on the saturating ideal density, −0.2 to
+0.2 mm on a trained one). Each point's edge ``e_i`` is read from the occupancy along its normal
(the first fall below half the sensitive points' mean occupancy inside), and ``δ`` is the
least-squares solution of ``e_i − e = −δ · lever_i`` (Gauss-Newton; 3-MAD outliers dropped;
repeated until the step is under 0.05°). Contrasts of fixed bands did not do: inside − outside
at ±1 mm put a trained bolt's spin 9° off, at ±0.5 mm an ideal nut's half a period (30°) off.
Measured from ±9° off the truth: 0.03–0.11° on the ideal density (nut, bolts, socket screw),
0.1–2.3° on the default scene's trained field (nuts, bolts).

Where the field shows an edge at fewer than ``spin_min_found`` of the sensitive points (a hex
socket it did not resolve: 30% on the default scene's socket screw), the spin is not
observable and is left as fitted. Models with a continuous symmetry (washers) have no spin.
"""

from __future__ import annotations

import numpy as np
import torch

from fitngp.fitting.config import FitConfig
from fitngp.fitting.fitness import beta_length, occupancy
from fitngp.fitting.models import ObjectModel, sample_surface
from fitngp.fitting.symmetry import _rot_z


def _clearance(mesh, points: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Distance from each point along its direction to the mesh (inf where the ray leaves it)."""
    out = np.full(len(points), np.inf)
    if len(points) == 0:
        return out
    locs, idx, _ = mesh.ray.intersects_location(points + 1e-6 * dirs, dirs, multiple_hits=False)
    if len(idx):
        out[idx] = np.linalg.norm(locs - points[idx], axis=1)
    return out


def spin_points(model: ObjectModel, cfg: FitConfig) -> tuple[np.ndarray, np.ndarray]:
    """(points (K, 3), normals (K, 3)) of the model's spin-sensitive surface, model frame, m.

    Sensitive: lever ``|n·(e_z × p)|`` above ``spin_min_lever_m``, and the model's own surface
    farther than the profile window (``spin_window_m``) along the normal both ways, so a point's
    edge is its own (in a hex socket the adjacent wall is 0.4–1.3 mm along the normal of a point
    near a corner). Cached in ``model.meta`` (the same samples every call: deterministic).
    """
    key = ("spin_points", cfg.spin_samples, cfg.spin_min_lever_m, cfg.spin_window_m, cfg.seed)
    if key not in model.meta:
        P, N = sample_surface(model.mesh, cfg.spin_samples, seed=cfg.seed + 7919)[:2]
        P, N = P.astype(np.float64), N.astype(np.float64)
        lever = np.abs(N[:, 1] * P[:, 0] - N[:, 0] * P[:, 1])   # n · (e_z × p)
        keep = np.nonzero(lever > cfg.spin_min_lever_m)[0]
        clear = np.minimum(_clearance(model.mesh, P[keep], N[keep]), _clearance(model.mesh, P[keep], -N[keep]))
        keep = keep[clear > cfg.spin_window_m + 1e-4]
        model.meta[key] = (P[keep], N[keep])
    return model.meta[key]


def _occupancy_at(density_field, pts: np.ndarray, cfg: FitConfig) -> np.ndarray:
    q = torch.as_tensor(pts.reshape(-1, 3), dtype=torch.float32, device=density_field.device)
    bl = beta_length(cfg)
    with torch.no_grad():
        vals = [occupancy(density_field.density(q[s:s + 400_000]).float(), bl) for s in range(0, len(q), 400_000)]
    return torch.cat(vals).cpu().numpy().astype(np.float64).reshape(pts.shape[:-1])


def refine_spin(density_field, model: ObjectModel, base_T_obj: np.ndarray, cfg: FitConfig,
                floor_z: float | None = None) -> tuple[np.ndarray, float | None]:
    """(the pose with its spin about the model's z refined, the turn applied in degrees).

    Gauss-Newton on the edges (module doc): each sensitive point's edge offset ``e_i`` along its
    normal is read from the field, and the spin error is the least-squares ``δ`` of
    ``e_i − e = −δ · lever_i`` (``e``: the edge of all of them), outliers beyond 3 MADs
    dropped; ``spin_iterations`` times. The turn is None (and the pose unchanged) where the spin
    is not observable: a continuous symmetry, too few sensitive points above the floor, no edge
    at fewer than ``spin_min_found`` of them.
    """
    T0 = np.asarray(base_T_obj, float)
    T = T0.copy()
    sym = model.symmetry
    P, N = spin_points(model, cfg)
    if sym.continuous or len(P) < 16:
        return T, None
    if len(P) > cfg.spin_field_points:
        # an even subset: the least-squares spin of 13 580 nut points needs a few thousand (each
        # point costs a profile of ~25 field queries per iteration: 4.5 s per nut on a trained field)
        keep = np.linspace(0, len(P) - 1, cfg.spin_field_points).round().astype(np.int64)
        P, N = P[keep], N[keep]
    lever = N[:, 1] * P[:, 0] - N[:, 0] * P[:, 1]   # signed: d(normal offset)/d(spin), m/rad
    w = cfg.spin_window_m
    offs = np.linspace(-w, w, int(round(2 * w / 1e-4)) + 1)
    total = 0.0
    limit = np.radians(min(180.0 / max(sym.order, 1), cfg.spin_search_deg))
    for _ in range(cfg.spin_iterations):
        surf = P @ T[:3, :3].T + T[:3, 3]
        keep = np.ones(len(P), bool) if floor_z is None else surf[:, 2] >= floor_z
        if keep.sum() < 16:
            return T0.copy(), None
        nrm = N[keep] @ T[:3, :3].T
        prof = _occupancy_at(density_field, surf[keep][None] + offs[:, None, None] * nrm[None], cfg)  # (O, n)
        mean = prof.mean(1)
        level = 0.5 * mean[offs <= -0.4e-3].max()
        if level < 0.1:
            return T0.copy(), None
        # each point's first crossing below the level, outward from 0.4 mm inside, interpolated
        start = int(np.searchsorted(offs, -0.4e-3))
        below = prof[start:] < level
        has = below.any(0)
        k = start + np.argmax(below, axis=0)
        k = np.maximum(k, 1)
        cols = np.arange(prof.shape[1])
        y0, y1 = prof[k - 1, cols], prof[k, cols]
        e = offs[k - 1] + (offs[k] - offs[k - 1]) * np.clip((y0 - level) / np.maximum(y0 - y1, 1e-9), 0, 1)
        lv = lever[keep]   # every point of spin_points has a lever above spin_min_lever_m
        # a feature the field did not resolve (a hex socket full of fog) shows no edge at most
        # of its points: 30% found on the default scene's socket screw, 86-99% on hex heads
        if has.sum() < 16 or has.mean() < cfg.spin_min_found:
            return T0.copy(), None
        r = e[has] - np.median(e[has])
        lv = lv[has]
        for _trim in range(2):
            delta = -float((lv * r).sum() / (lv * lv).sum())
            res = r + delta * lv
            mad = float(np.median(np.abs(res - np.median(res)))) + 1e-6
            inl = np.abs(res) < 3 * 1.4826 * mad
            if inl.sum() < 16:
                break
            lv, r = lv[inl], r[inl]
        delta = -float((lv * r).sum() / (lv * lv).sum())
        step = float(np.clip(-delta, -np.radians(10.0), np.radians(10.0)))
        if abs(total + step) > limit:
            break
        total += step
        T[:3, :3] = T[:3, :3] @ _rot_z(step)
        if abs(step) < np.radians(0.05):
            break
    return T, float(np.degrees(total))
