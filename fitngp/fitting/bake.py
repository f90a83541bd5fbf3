"""Bakes of a density field: occupancy grids around proposals, density over the workspace.

The fit evaluates its fitness 200 × 216 × 2560 times per object; querying a field's network for
each is what made the probe slow. A bake queries the field once per node of a small box around
each proposal (a 56 mm cube at 0.5 mm: 1.4 M queries) and the fit then reads it by trilinear
lookup (:mod:`fitngp.fitting.fitness`).
"""

from __future__ import annotations

import numpy as np
import torch

from fitngp.fitting.density import DensityField
from fitngp.fitting.fitness import OccupancyGrids, occupancy


def _grid_points(origin: np.ndarray, shape: tuple[int, int, int], voxel: float, device: torch.device,
                 ) -> torch.Tensor:
    axes = [torch.arange(n, device=device, dtype=torch.float32) * voxel + float(o) for o, n in zip(origin, shape)]
    gx, gy, gz = torch.meshgrid(*axes, indexing="ij")
    return torch.stack([gx, gy, gz], dim=-1).reshape(-1, 3)


def grid_shape(box_min: np.ndarray, box_max: np.ndarray, voxel: float) -> tuple[int, int, int]:
    """Nodes per axis of a grid over [box_min, box_max] at ``voxel``."""
    nx, ny, nz = (int(np.ceil((hi - lo) / voxel - 1e-9)) + 1 for lo, hi in zip(box_min, box_max))
    return nx, ny, nz


def bake_density(field: DensityField, box_min: np.ndarray, box_max: np.ndarray, voxel: float,
                 chunk: int = 1 << 20, mask: np.ndarray | None = None) -> tuple[torch.Tensor, np.ndarray]:
    """σ (1/m) at the nodes of a grid over [box_min, box_max]: ((nx, ny, nz) tensor, origin (3,)).
    ``mask`` ((nx, ny, nz) bool): query the field only at those nodes (σ = 0 elsewhere)."""
    box_min = np.asarray(box_min, float)
    box_max = np.asarray(box_max, float)
    shape = grid_shape(box_min, box_max, voxel)
    dev = field.device
    pts = _grid_points(box_min, shape, voxel, dev)
    if mask is not None:
        sel = torch.as_tensor(np.asarray(mask, bool).reshape(-1), device=dev)
        pts = pts[sel]
    out = torch.empty(len(pts), dtype=torch.float32, device=dev)
    with torch.no_grad():
        for s in range(0, len(pts), chunk):
            out[s:s + chunk] = field.density(pts[s:s + chunk]).float()
    if mask is not None:
        full = torch.zeros(int(np.prod(shape)), dtype=torch.float32, device=dev)
        full[sel] = out
        out = full
    return out.reshape(shape), box_min


def bake_occupancy_boxes(field: DensityField, box_mins: np.ndarray, box_maxs: np.ndarray, voxel: float,
                         beta_len: float, device: torch.device | None = None,
                         floor_z: float | None = None, masks: list | None = None) -> OccupancyGrids:
    """Occupancy grids over the boxes [box_mins[p], box_maxs[p]] (P, 3), in one coefficient table.

    ``floor_z``: the table plane plus a margin; surface points below it are ignored by the fit.
    ``masks``: per box, None or the nodes to query (:func:`shell_mask`; occupancy 0 elsewhere).
    """
    box_mins = np.asarray(box_mins, float).reshape(-1, 3)
    box_maxs = np.asarray(box_maxs, float).reshape(-1, 3)
    dev = device or field.device
    nodes = []
    for k, (lo, hi) in enumerate(zip(box_mins, box_maxs)):
        sigma, _ = bake_density(field, lo, hi, voxel, mask=None if masks is None else masks[k])
        nodes.append(occupancy(sigma, beta_len).to(dev))
    fz = None if floor_z is None else torch.full((len(box_mins),), float(floor_z), device=dev)
    return OccupancyGrids.from_nodes(nodes, torch.as_tensor(box_mins, dtype=torch.float32, device=dev), voxel, fz)


def proposal_boxes(centres: np.ndarray, extents: np.ndarray | None, radius: float, margin: float,
                   floor: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Bake boxes: the proposal's extent (or a cube of the model radius) plus ``margin``, clipped
    below at ``floor`` (nothing under the table plane matters to the fit)."""
    centres = np.asarray(centres, float).reshape(-1, 3)
    half = np.full_like(centres, radius)
    if extents is not None:
        ext = np.asarray(extents, float).reshape(-1, 3)
        has = (ext > 0).all(axis=1)
        half[has] = 0.5 * ext[has]
    lo, hi = centres - half - margin, centres + half + margin
    if floor is not None:
        lo[:, 2] = np.maximum(lo[:, 2], floor)
    return lo, hi


def shell_mask(points: np.ndarray, box_min: np.ndarray, box_max: np.ndarray, voxel: float,
               margin: float) -> np.ndarray:
    """(nx, ny, nz) bool: the nodes of the grid over [box_min, box_max] within about ``margin``
    (a cube's half side, rounded up to whole voxels, plus the 8 corners of each point's cell) of
    any of ``points`` (N, 3) m. A fit that reads only near those points needs no other node: a
    polish's bake of the shell around a part's surface samples queries a few times fewer nodes
    than its box."""
    from scipy import ndimage

    shape = grid_shape(np.asarray(box_min, float), np.asarray(box_max, float), voxel)
    mask = np.zeros(shape, bool)
    idx = np.floor((np.asarray(points, float) - np.asarray(box_min, float)) / voxel).astype(np.int64)
    idx = idx[np.all((idx >= 0) & (idx < np.array(shape) - 1), axis=1)]
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                mask[idx[:, 0] + dx, idx[:, 1] + dy, idx[:, 2] + dz] = True
    steps = int(np.ceil(margin / voxel))
    if steps > 0 and mask.any():
        mask = ndimage.binary_dilation(mask, structure=np.ones((3, 3, 3), bool), iterations=steps)
    return mask
