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


def bake_density(field: DensityField, box_min: np.ndarray, box_max: np.ndarray, voxel: float,
                 chunk: int = 1 << 20) -> tuple[torch.Tensor, np.ndarray]:
    """σ (1/m) at the nodes of a grid over [box_min, box_max]: ((nx, ny, nz) tensor, origin (3,))."""
    box_min = np.asarray(box_min, float)
    box_max = np.asarray(box_max, float)
    shape = tuple(int(np.ceil((hi - lo) / voxel - 1e-9)) + 1 for lo, hi in zip(box_min, box_max))
    dev = field.device
    pts = _grid_points(box_min, shape, voxel, dev)  # type: ignore[arg-type]
    out = torch.empty(len(pts), dtype=torch.float32, device=dev)
    with torch.no_grad():
        for s in range(0, len(pts), chunk):
            out[s:s + chunk] = field.density(pts[s:s + chunk]).float()
    return out.reshape(shape), box_min


def bake_occupancy_boxes(field: DensityField, box_mins: np.ndarray, box_maxs: np.ndarray, voxel: float,
                         beta_len: float, device: torch.device | None = None,
                         floor_z: float | None = None) -> OccupancyGrids:
    """Occupancy grids over the boxes [box_mins[p], box_maxs[p]] (P, 3), in one coefficient table.

    ``floor_z``: the table plane plus a margin; surface points below it are ignored by the fit.
    """
    box_mins = np.asarray(box_mins, float).reshape(-1, 3)
    box_maxs = np.asarray(box_maxs, float).reshape(-1, 3)
    dev = device or field.device
    nodes = []
    for lo, hi in zip(box_mins, box_maxs):
        sigma, _ = bake_density(field, lo, hi, voxel)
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
