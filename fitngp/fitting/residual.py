"""A second part in a cluster that holds a fitted one: the matter the fitted parts leave.

Parts that touch are one density cluster, and the fit starts each model at the cluster's centre:
the part that explains the cluster best is found, and a smaller one beside it often is not (on
the realistic suite: an M10 washer against an M12 nut, an M6 bolt against an L bracket, a knob
beside two nuts). Once the first pass has accepted parts, what they explain is known: the field's
density inside each accepted part and within ``fit.residual_gap_m`` of its surface.
:class:`ExplainedAway` is the field with that matter taken out (σ = 0 there), and
:func:`residual_proposals` finds, inside each proposal that holds an accepted part, the clusters
of the matter left over (at least ``fit.residual_min_mm3``). The fit then runs again on that
field at those clusters only: its fitness, clutter, coverage and volume checks see the second
part alone, as they saw a part alone in its own cluster, and an accepted part cannot be fitted
twice (its matter is gone). :func:`fitngp.fitting.workflow.fit` does both passes
(``residual`` in the fit report: the clusters and what the second pass found there).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from fitngp.fitting.config import FitConfig
from fitngp.fitting.fitness import beta_length
from fitngp.fitting.models import ObjectModel
from fitngp.fitting.proposals import Proposal, propose_from_density


def _dense_surface(model: ObjectModel, spacing: float) -> np.ndarray:
    key = ("dense_surface", round(spacing, 6))
    if key not in model.meta:
        import trimesh

        n = int(np.clip(model.mesh.area / spacing ** 2, 2000, 400_000))
        pts, _ = trimesh.sample.sample_surface_even(model.mesh, n, seed=0)
        model.meta[key] = np.asarray(pts, float)
    return model.meta[key]


class ExplainedAway:
    """``base`` (a density field) with the matter of posed parts taken out: σ = 0 inside each part
    and within ``gap`` (m) of its surface. Every other attribute is the base field's."""

    def __init__(self, base, parts: list[tuple[ObjectModel, np.ndarray]], gap: float):
        self.base = base
        self.device = base.device
        self.grids: list[tuple[torch.Tensor, float, torch.Tensor]] = []
        for model, T in parts:
            T = np.asarray(T, float)
            res = float(np.clip(model.diameter / 80.0, 0.0005, 0.002))
            V = np.asarray(model.mesh.vertices, float) @ T[:3, :3].T + T[:3, 3]
            lo, hi = V.min(0) - gap - res, V.max(0) + gap + res
            shape = np.maximum(np.ceil((hi - lo) / res).astype(int) + 1, 2)
            axes = [lo[k] + res * np.arange(shape[k]) for k in range(3)]
            P = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
            Pm = (P - T[:3, 3]) @ T[:3, :3]
            near = np.isfinite(cKDTree(_dense_surface(model, max(res, 0.0003))).query(
                Pm, distance_upper_bound=gap + 0.5 * res)[0])
            inside = np.zeros(len(Pm), bool)
            rest = ~near
            if rest.any():
                inside[rest] = model.mesh.contains(Pm[rest])
            mask = torch.as_tensor((near | inside).reshape(tuple(shape)), device=self.device)
            self.grids.append((torch.as_tensor(lo, dtype=torch.float32, device=self.device), res, mask))

    def explained(self, q: torch.Tensor) -> torch.Tensor:
        """(N,) bool: the points of ``q`` (N, 3) that the parts explain."""
        out = torch.zeros(q.shape[0], dtype=torch.bool, device=q.device)
        for lo, res, mask in self.grids:
            idx = torch.round((q.detach().float() - lo) / res).long()
            shape = torch.tensor(mask.shape, device=q.device)
            ok = ((idx >= 0) & (idx < shape)).all(-1)
            if ok.any():
                i = idx[ok]
                hit = torch.zeros_like(ok)
                hit[ok] = mask[i[:, 0], i[:, 1], i[:, 2]]
                out |= hit
        return out

    def density(self, q: torch.Tensor) -> torch.Tensor:
        sigma = self.base.density(q)
        gone = self.explained(q.reshape(-1, 3)).reshape(sigma.shape)
        return torch.where(gone, torch.zeros_like(sigma), sigma)

    def __getattr__(self, name: str):
        # only reached for what this class does not define (refined poses, render, …)
        if name == "base":
            raise AttributeError(name)
        return getattr(self.base, name)


def _clusters_in_box(field_, prop, extent: np.ndarray, table_z: float, cfg: FitConfig, min_mm3: float,
                     seeds: int = 0) -> list[Proposal]:
    """The clusters of ``field_``'s matter in ``prop``'s box (``extent`` about its centre, 2 mm
    more each side, down to the table), the proposals' own threshold, of at least ``min_mm3``;
    largest first (none where the box does not reach above the table's clearance)."""
    lo = np.asarray(prop.centre, float) - 0.5 * extent - 0.002
    hi = np.asarray(prop.centre, float) + 0.5 * extent + 0.002
    lo[2] = table_z
    if hi[2] <= table_z + cfg.table_clearance_m + cfg.proposal_voxel_m:
        return []
    with torch.no_grad():
        found, _ = propose_from_density(field_, lo, hi, table_z, voxel=cfg.proposal_voxel_m,
                                        beta_len=beta_length(cfg), occupied=cfg.proposal_occupancy,
                                        clearance=cfg.table_clearance_m, min_volume_mm3=min_mm3,
                                        merge=cfg.proposal_merge_m, seeds=seeds)
    return found


def residual_proposals(residual: ExplainedAway, proposals: list, results: list, table_z: float,
                       cfg: FitConfig) -> list[tuple[int, Proposal]]:
    """(index of the proposal it lies in, cluster) for each cluster of at least
    ``cfg.residual_min_mm3`` of the matter left in a proposal's box that holds an accepted part."""
    out: list[tuple[int, Proposal]] = []
    held = sorted({r.proposal for r in results if 0 <= r.proposal < len(proposals)})
    for p in held:
        extent = getattr(proposals[p], "extent", None)
        ext = np.full(3, 0.03) if extent is None else np.asarray(extent, float)
        out += [(p, c) for c in _clusters_in_box(residual, proposals[p], ext, table_z, cfg, cfg.residual_min_mm3)]
    return out


def split_proposals(field_, proposals: list, results: list, table_z: float, cfg: FitConfig
                    ) -> list[tuple[int, Proposal]]:
    """(index, the cluster again with its seeds) for each proposal of at least ``cfg.split_min_mm3``
    where no part was accepted, the ``cfg.split_max_clusters`` largest: its box's matter proposed
    again on ``field_`` with the k-means seeds (:func:`~fitngp.fitting.proposals.cluster_seeds`,
    k = 2 … ``cfg.split_seeds``), the largest cluster of it kept."""
    out: list[tuple[int, Proposal]] = []
    held = {r.proposal for r in results}
    vol = [float(getattr(prop, "volume_mm3", 0.0) or 0.0) for prop in proposals]
    left = sorted((p for p in range(len(proposals)) if p not in held and vol[p] >= cfg.split_min_mm3),
                  key=lambda p: -vol[p])[:cfg.split_max_clusters]
    for p in sorted(left):
        extent = getattr(proposals[p], "extent", None)
        if extent is None or not np.all(np.asarray(extent, float) > 0):
            continue
        found = _clusters_in_box(field_, proposals[p], np.asarray(extent, float), table_z, cfg, cfg.split_min_mm3,
                                 seeds=cfg.split_seeds)
        if found:
            out.append((p, found[0]))
    return out
