"""The Fit-NGP occupancy and fitness, and their fast evaluation on a baked occupancy grid.

Occupancy (paper): ``s(x) = 1 − exp(−exp(σ_raw(x)) · β)`` with Instant-NGP's raw output σ_raw
and β = 0.01. Our fields report σ in 1/m *after* their activation, so ``exp(σ_raw)`` is the
density in the paper's length units: ``exp(σ_raw) = σ · L`` where L (``beta_unit_m``) is the
length of one such unit in metres. Hence

    s(x) = 1 − exp(−σ(x) · β_len),   β_len = β · L   (FitConfig.beta · FitConfig.beta_unit_m)

β_len is a length: s is the opacity of a β_len-long segment of the field at x. The defaults
(β = 0.01, L = 0.1 m → β_len = 1 mm) make s ≈ 0.63 where σ = 1000/m (0.5 mm of such matter
hides 40% of a ray) and ≈ 1 in solid matter.

Fitness (paper): ``f(ξ) = mean_{X_S} s(ξ(x)) − mean_{X_N} s(ξ(x))`` with the surface band
``X_S = {x_i + n_i·[−δ_S, δ_S]}`` and the normal band ``X_N = {x_i + n_i·(δ_S, δ_S + δ_N]}``,
``samples_per_band`` evenly spaced samples in each (the paper's practice: δ_S = 0, one sample at
δ_N = 5 mm).

Fast evaluation: the occupancy is baked once per proposal on a node grid (≤ 0.5 mm) and stored
as a *cell table*: one row of the 8 corner values per cell, channels last, so a lookup is one
index computation and one contiguous 8-float gather (the probe: 1.8× faster than grid_sample).
Value and analytic gradient come from the same 8 corners (:func:`trilinear`), so the optimiser
needs no autograd through the gather.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from fitngp.fitting.config import FitConfig
from fitngp.fitting.density import DensityField
from fitngp.fitting.models import ObjectModel


def beta_length(cfg: FitConfig) -> float:
    """β_len in metres: the occupancy length that maps σ (1/m) to the paper's occupancy."""
    return float(cfg.beta * cfg.beta_unit_m)


def occupancy(sigma: torch.Tensor, beta_len: float) -> torch.Tensor:
    """s = 1 − exp(−σ β_len): σ (1/m, any shape) → occupancy in [0, 1)."""
    return -torch.expm1(-sigma.clamp_min(0) * beta_len)


def band_offsets(cfg: FitConfig) -> tuple[np.ndarray, np.ndarray]:
    """(offsets along the normal in m, weight of each): the fitness is Σ_b w_b · mean_i s(x_i + o_b n_i)."""
    k = cfg.samples_per_band
    if cfg.delta_s > 0 and k > 1:
        surf = np.linspace(-cfg.delta_s, cfg.delta_s, k)
    else:
        surf = np.zeros(1) if cfg.delta_s == 0 else np.linspace(-cfg.delta_s, cfg.delta_s, max(k, 1))
    # delta_in > 0: the "surface" band sits that far inside the model (a soft trained field reads
    # s ~ 0.35 on the true surface; the paper's band rewards sinking a smaller model into matter)
    offs = [surf - cfg.delta_in]
    w = [np.full(len(surf), 1.0 / len(surf))]
    if cfg.use_normal_samples:
        norm = cfg.delta_s + cfg.delta_n * np.arange(1, k + 1) / k
        offs.append(norm)
        w.append(np.full(len(norm), -1.0 / len(norm)))
    return np.concatenate(offs), np.concatenate(w)


@dataclass
class SampleSet:
    """The band samples of M models, all with the same point count N.

    ``points``: (M, N, B, 3) float32 model frame; ``weights``: (B,) band weights (surface +, normal −).
    Prefixes ``[:, :n]`` are uniform random subsets (the surface samples are i.i.d.), which the
    coarse-to-fine schedule uses.
    """

    points: torch.Tensor
    weights: torch.Tensor
    normal_band: torch.Tensor  # (B,) bool: the band is a normal (free-space) band
    surface: torch.Tensor      # (M, N, 3) the surface points themselves
    volumes: torch.Tensor      # (M,) each model's volume, mm³ (who may prune whom)

    @property
    def n_points(self) -> int:
        return int(self.points.shape[1])

    @staticmethod
    def build(models: list[ObjectModel], cfg: FitConfig, device: torch.device) -> SampleSet:
        offs, w = band_offsets(cfg)
        n = min(len(m.points) for m in models)
        P = np.stack([m.points[:n, None, :] + offs[None, :, None] * m.normals[:n, None, :] for m in models])
        return SampleSet(torch.as_tensor(P, dtype=torch.float32, device=device),
                         torch.as_tensor(w, dtype=torch.float32, device=device),
                         torch.as_tensor(w < 0, device=device),
                         torch.as_tensor(np.stack([m.points[:n] for m in models]), dtype=torch.float32,
                                         device=device),
                         torch.as_tensor([float(m.volume_mm3) for m in models], dtype=torch.float32, device=device))


def _cell_coefficients(nodes: torch.Tensor) -> torch.Tensor:
    """(nx, ny, nz) node values → (Cx·Cy·Cz, 8) trilinear coefficients, outermost cells zero."""
    nx, ny, nz = nodes.shape
    cx, cy, cz = nx - 1, ny - 1, nz - 1

    def k(a: int, b: int, c: int) -> torch.Tensor:
        return nodes[a:a + cx, b:b + cy, c:c + cz]

    c000, c100, c010, c001 = k(0, 0, 0), k(1, 0, 0), k(0, 1, 0), k(0, 0, 1)
    c110, c101, c011, c111 = k(1, 1, 0), k(1, 0, 1), k(0, 1, 1), k(1, 1, 1)
    coef = torch.stack([c000, c100 - c000, c010 - c000, c001 - c000,
                        c110 - c100 - c010 + c000, c101 - c100 - c001 + c000, c011 - c010 - c001 + c000,
                        c111 - c110 - c101 - c011 + c100 + c010 + c001 - c000], dim=-1)
    coef[0] = 0
    coef[-1] = 0
    coef[:, 0] = 0
    coef[:, -1] = 0
    coef[:, :, 0] = 0
    coef[:, :, -1] = 0
    return coef.reshape(cx * cy * cz, 8)


@dataclass
class OccupancyGrids:
    """P baked occupancy grids (each its own size) stored as one table of trilinear coefficients.

    ``table``: (Σ C_p, 8) float32, C_p = Cx·Cy·Cz cells of grid p; row = the cell's polynomial
    ``v(f) = a0 + a1 fx + a2 fy + a3 fz + a4 fx fy + a5 fx fz + a6 fy fz + a7 fx fy fz`` in the
    cell's local coordinates f ∈ [0, 1]³ (the same trilinear interpolation as from the 8 corners,
    but value and gradient cost ~20 scalar products per point instead of ~100).
    ``origins``: (P, 3) position of node (0, 0, 0) of each grid, m; ``voxel``: m;
    ``cells``: (P, 3) float cells per axis; ``strides``: (P, 3) float; ``offsets``: (P,) int64
    first row of each grid. The outermost layer of cells is zero, and points outside a grid are
    clamped into it, so they read occupancy 0 and gradient 0 without a mask.
    """

    table: torch.Tensor
    origins: torch.Tensor
    voxel: float
    cells: torch.Tensor
    strides: torch.Tensor
    offsets: torch.Tensor
    floor_z: torch.Tensor | None = None  # (P,) samples of surface points below this z are ignored

    @property
    def device(self) -> torch.device:
        return self.table.device

    @property
    def nbytes(self) -> int:
        return self.table.numel() * self.table.element_size()

    @staticmethod
    def from_nodes(nodes: list[torch.Tensor] | torch.Tensor, origins: torch.Tensor, voxel: float,
                   floor_z: torch.Tensor | None = None) -> OccupancyGrids:
        """From node values, one (nx, ny, nz) tensor per grid (occupancy at ``origin + voxel·index``)."""
        tables, cells = [], []
        for n in nodes:
            tables.append(_cell_coefficients(n))
            cells.append([n.shape[0] - 1, n.shape[1] - 1, n.shape[2] - 1])
        dev = tables[0].device
        c = torch.tensor(cells, dtype=torch.int64, device=dev)
        sizes = c.prod(dim=1)
        offsets = torch.cumsum(sizes, 0) - sizes
        strides = torch.stack([c[:, 1] * c[:, 2], c[:, 2], torch.ones_like(c[:, 2])], dim=1)
        return OccupancyGrids(torch.cat(tables).contiguous(), origins.to(device=dev, dtype=torch.float32),
                              float(voxel), c.to(torch.float32), strides.to(torch.float32), offsets, floor_z)


def trilinear(grids: OccupancyGrids, points: torch.Tensor, grid_index: torch.Tensor, grad: bool = True,
              ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Occupancy and its spatial gradient at ``points`` (H, K, 3) in grid ``grid_index`` (H,).

    Returns (value (H, K), gradient (H, K, 3) in 1/m or None), both from one gather of the
    cell's 8 coefficients.
    """
    u = (points - grids.origins[grid_index][:, None, :]) * (1.0 / grids.voxel)
    u = torch.nan_to_num(u, nan=-1.0)  # a diverged hypothesis reads 0 instead of a wild index
    hi = (grids.cells[grid_index] - 1)[:, None, :]
    i = torch.minimum(u.floor().clamp_min(0), hi)
    f = (u - i).clamp(0.0, 1.0)
    # per-grid strides; float32 is exact for cell indices below 2^24 (a 256³ grid)
    flat = (i * grids.strides[grid_index][:, None, :]).sum(-1).to(torch.int64) + grids.offsets[grid_index][:, None]
    shape = flat.shape
    # one contiguous 8-float row per point; its columns are read strided (a transpose copy
    # measured slower than the strided reads)
    a = grids.table.index_select(0, flat.reshape(-1)).t()   # (8, N) view
    f = f.reshape(-1, 3).t()
    fx, fy, fz = f[0], f[1], f[2]
    A = torch.addcmul(a[4], fz, a[7])                 # a4 + a7 fz
    gx = torch.addcmul(torch.addcmul(a[1], fy, A), fz, a[5])
    Bq = torch.addcmul(a[2], fz, a[6])                # a2 + a6 fz
    val = torch.addcmul(torch.addcmul(torch.addcmul(a[0], fx, gx), fy, Bq), fz, a[3])
    if not grad:
        return val.view(shape), None
    gy = torch.addcmul(Bq, fx, A)
    gz = torch.addcmul(torch.addcmul(a[3], fx, torch.addcmul(a[5], fy, a[7])), fy, a[6])
    g = torch.stack([gx, gy, gz], dim=-1).mul_(1.0 / grids.voxel)
    return val.view(shape), g.view(*shape, 3)


def fitness_direct(field: DensityField, model: ObjectModel, base_T_obj: np.ndarray, cfg: FitConfig,
                   chunk: int = 500_000) -> np.ndarray:
    """Fitness of poses (B, 4, 4) by querying the density field itself (no bake): the reference."""
    T = np.asarray(base_T_obj, float).reshape(-1, 4, 4)
    offs, w = band_offsets(cfg)
    P = model.points[:, None, :] + offs[None, :, None] * model.normals[:, None, :]   # (N, B, 3)
    Y = np.einsum("hij,nbj->hnbi", T[:, :3, :3], P) + T[:, None, None, :3, 3]        # (H, N, B, 3)
    pts = torch.as_tensor(Y.reshape(-1, 3), dtype=torch.float32, device=field.device)
    bl = beta_length(cfg)
    out = []
    with torch.no_grad():
        for s in range(0, len(pts), chunk):
            out.append(occupancy(field.density(pts[s:s + chunk]).float(), bl))
    s_val = torch.cat(out).reshape(Y.shape[:3]).cpu().numpy().astype(np.float64)
    return (s_val.mean(axis=1) * w[None, :]).sum(axis=1)
