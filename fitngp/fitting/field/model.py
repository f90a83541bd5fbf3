"""The radiance field's model and its volume renderer.

Geometry: a dense density grid over a box that stands on the table plane (z = ``table_z``).
The table is known, so it is not learned as density: every ray ends on the plane, where a 2D
colour texture (0.5 mm texels) supplies the colour of whatever light is left. The density
then only has to explain the objects, and fog above the table has nothing to hide behind —
the distortion loss pushes each ray's weight onto one surface, either an object or the table.

Appearance: a coarser feature grid decoded with the view direction (SH degree 2) by a tiny
MLP, so metal glints need not be baked into density.

Empty space: an occupancy grid over the density cells, a conservative bound (max over each
cell's 8 vertices of σ, a trilinear interpolant never exceeds them), refreshed every few
steps; samples in empty cells are dropped before any gather. Samples whose weight is tiny
skip the colour gather.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from fitngp.fitting.field.grid import DenseGrid, Texture2D


def sh2(d: torch.Tensor) -> torch.Tensor:
    """Real spherical harmonics up to degree 2 of unit directions (N, 3) → (N, 9)."""
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    return torch.stack([
        torch.full_like(x, 0.28209479), 0.48860251 * y, 0.48860251 * z, 0.48860251 * x,
        1.09254843 * x * y, 1.09254843 * y * z, 0.31539157 * (3 * z * z - 1),
        1.09254843 * x * z, 0.54627421 * (x * x - y * y)], 1)


@dataclass
class RayBundle:
    """Rays in the base frame: ``origins`` (B, 3) m, ``dirs`` (B, 3) unit."""

    origins: torch.Tensor
    dirs: torch.Tensor


class TablePyramid(nn.Module):
    """RGB logits of the table plane: a sum of bilinear textures at several texel sizes."""

    def __init__(self, xy_min, xy_max, texel: float, factors=(8, 2, 1), device: torch.device | str = "cpu"):
        super().__init__()
        self.levels = nn.ModuleList([Texture2D(xy_min, xy_max, texel * f, 3, device=device) for f in factors])

    def forward(self, xy: torch.Tensor) -> torch.Tensor:
        out = self.levels[0](xy)
        for lv in self.levels[1:]:
            out = out + lv(xy)
        return out


class FieldModel(nn.Module):
    """Density + colour over ``[box_min, box_max]``; ``box_min[2]`` is the table plane."""

    box_min: torch.Tensor  # buffers, registered in __init__
    box_max: torch.Tensor
    occupancy: torch.Tensor

    def __init__(self, box_min, box_max, voxel: float, colour_voxel_ratio: float = 2.0,
                 colour_features: int = 12, table_texel: float = 0.0005, density_scale: float = 2000.0,
                 step_ratio: float = 0.5, device: torch.device | str = "cpu", density_init: float = -6.0):
        super().__init__()
        device = torch.device(device)
        bmin = torch.as_tensor(box_min, dtype=torch.float32, device=device)
        bmax = torch.as_tensor(box_max, dtype=torch.float32, device=device)
        self.register_buffer("box_min", bmin.clone())
        self.register_buffer("box_max", bmax.clone())
        self.colour_voxel_ratio = float(colour_voxel_ratio)
        self.colour_features = int(colour_features)
        self.density_scale = float(density_scale)
        self.step_ratio = float(step_ratio)
        self.table_texel = float(table_texel)
        self.voxel = float(voxel)
        self.density = DenseGrid(bmin, bmax, voxel, 1, init=density_init, device=device)
        self.colour = DenseGrid(bmin, bmax, voxel * colour_voxel_ratio, colour_features, init_std=0.1,
                                device=device)
        # the table's colour: a sum of textures at 8×, 2× and 1× the texel, so the coarse level
        # learns in a few steps (few rays touch each fine texel) and the fine one adds the lines
        self.table = TablePyramid(bmin[:2], bmax[:2], table_texel, device=device)
        self.mlp = nn.Sequential(nn.Linear(colour_features + 9, 32), nn.ReLU(inplace=True), nn.Linear(32, 3)).to(device)
        self.register_buffer("occupancy", torch.ones(self._cells(), dtype=torch.bool, device=device))
        self.occ_top = float(bmax[2])
        # the coarse occupancy of sample(): (the occupancy it came from, its version, the grid, its
        # occupied fraction)
        self._coarse: tuple[torch.Tensor, int, torch.Tensor, float] | None = None

    # ------------------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return self.box_min.device

    @property
    def table_z(self) -> float:
        return float(self.box_min[2])

    @property
    def step(self) -> float:
        """Ray-marching step, m."""
        return self.voxel * self.step_ratio

    def _cells(self) -> tuple[int, int, int]:
        X, Y, Z = self.density.shape
        return (X - 1, Y - 1, Z - 1)

    def set_voxel(self, voxel: float) -> None:
        """Coarse-to-fine: resample density and colour onto a finer lattice (same function)."""
        if abs(voxel - self.voxel) < 1e-12:
            return
        self.density = self.density.resampled(voxel)
        self.colour = self.colour.resampled(voxel * self.colour_voxel_ratio)
        self.voxel = float(voxel)
        self.occupancy = torch.ones(self._cells(), dtype=torch.bool, device=self.device)
        self.occ_top = float(self.box_max[2])

    def sigma(self, points: torch.Tensor) -> torch.Tensor:
        """(N, 3) → (N,) σ, 1/m."""
        return self.density_scale * F.softplus(self.density(points)[:, 0])

    def rgb(self, points: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        feat = self.colour(points)
        return torch.sigmoid(self.mlp(torch.cat([feat, sh2(dirs)], 1)))

    def table_rgb(self, xy: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.table(xy))

    @torch.no_grad()
    def vertex_sigma(self) -> torch.Tensor:
        """(X, Y, Z) σ at the density vertices."""
        return self.density_scale * F.softplus(self.density.vertex_values()[..., 0])

    @torch.no_grad()
    def update_occupancy(self, threshold: float | torch.Tensor, dilate: bool = True,
                         keep: torch.Tensor | None = None) -> float:
        """Recompute the occupancy of every cell from the density; returns the occupied fraction.

        A cell is occupied when the opacity of one marching step at the largest σ of its 8
        vertices exceeds ``threshold`` (a trilinear interpolant never exceeds its corners, so
        no sample that matters is pruned). Dilating by one cell lets surfaces still forming
        grow into their neighbours. ``keep``: a bool mask over the cells that stay occupied
        whatever their density (cells no training view has looked at yet, while a scan streams in).
        ``threshold``: one for every cell, or a tensor of the occupancy grid's shape.
        """
        cell_max = _cell_max(self.vertex_sigma())
        occ = (1 - torch.exp(-cell_max * self.step)) > threshold
        if dilate:
            occ = _dilate(occ)
        self.occupancy = occ if keep is None else occ | keep
        self._update_top()
        return float(self.occupancy.float().mean())

    @torch.no_grad()
    def cell_centres_axes(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The occupancy cells' centres along x, y and z (m): cell (i, j, k) is at (x[i], y[j], z[k])."""
        v = self.density.voxel
        X, Y, Z = self._cells()
        return tuple(self.box_min[a] + (torch.arange(n, device=self.device, dtype=torch.float32) + 0.5) * v[a]
                     for a, n in enumerate((X, Y, Z)))  # type: ignore[return-value]

    def _update_top(self) -> None:
        """Height of the highest occupied cell: rays start marching there (objects are low and
        the box is tall, so this removes most of the empty candidates before any lookup)."""
        zs = self.occupancy.any(1).any(0).nonzero()
        Z = self.occupancy.shape[2]
        top = int(zs.max()) + 1 if zs.numel() else 0
        self.occ_top = float(self.box_min[2] + (self.box_max[2] - self.box_min[2]) * top / Z)

    def grid_state(self) -> dict:
        """Everything needed to rebuild this model (shapes included)."""
        return {"voxel": self.voxel, "state": {k: v.detach().clone() for k, v in self.state_dict().items()}}

    def load_grid_state(self, st: dict) -> None:
        voxel = float(st["voxel"])
        if abs(voxel - self.voxel) > 1e-12:
            dev = self.device
            self.density = DenseGrid(self.box_min, self.box_max, voxel, 1, device=dev)
            self.colour = DenseGrid(self.box_min, self.box_max, voxel * self.colour_voxel_ratio,
                                    self.colour_features, device=dev)
            self.voxel = voxel
            self.occupancy = torch.ones(self._cells(), dtype=torch.bool, device=dev)
        self.load_state_dict({k: v.to(self.device) for k, v in st["state"].items()})
        self._update_top()

    # ------------------------------------------------------------------------------------------
    # rays

    def ray_limits(self, o: torch.Tensor, d: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Box entry ``t0``, end ``t1`` = min(box exit, table plane), ``valid``, ``on_table``.

        ``on_table``: the ray reaches the table plane inside the box's footprint (it ends there).
        """
        inv = 1.0 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
        ta = (self.box_min - o) * inv
        tb = (self.box_max - o) * inv
        tmin = torch.minimum(ta, tb).amax(1).clamp(min=0.0)
        tmax = torch.maximum(ta, tb).amin(1)
        t_plane = torch.where(d[:, 2] < -1e-6, (self.box_min[2] - o[:, 2]) * inv[:, 2], torch.full_like(tmin, 1e9))
        t1 = torch.minimum(tmax, t_plane)
        on_table = t_plane <= tmax + 1e-7
        valid = t1 > tmin
        # skip the empty slab above the highest occupied cell (rays from above only)
        t_top = torch.where(d[:, 2] < -1e-6, (self.occ_top - o[:, 2]) * inv[:, 2], torch.zeros_like(tmin))
        tmin = torch.maximum(tmin, torch.minimum(t_top, t1))
        return tmin, t1, valid, on_table & valid

    def sample(self, o: torch.Tensor, d: torch.Tensor, t0: torch.Tensor, t1: torch.Tensor, valid: torch.Tensor,
               jitter: bool, generator: torch.Generator | None = None, max_candidates: int = 1 << 22):
        """Packed samples in occupied cells: (ray_id, t) sorted by ray then t; step = self.step."""
        step = self.step
        span = torch.where(valid, t1 - t0, torch.zeros_like(t0)).detach()
        n_max = int(math.ceil(float(span.max()) / step)) if span.numel() else 0
        if n_max <= 0:
            e = torch.empty(0, device=o.device)
            return e.long(), e
        if jitter:
            off = torch.rand(o.shape[0], 1, device=o.device, generator=generator)
        else:
            off = torch.full((o.shape[0], 1), 0.5, device=o.device)
        ids_out, t_out = [], []
        X, Y, Z = self.occupancy.shape
        occ = self.occupancy.reshape(-1)
        cmax = torch.tensor([X - 1, Y - 1, Z - 1], device=o.device)
        vox = (self.box_max - self.box_min) / cmax.add(1).float()
        k = torch.arange(n_max, device=o.device, dtype=torch.float32)
        # two levels: the first sample of every G consecutive ones is tested against the coarse
        # grid of COARSE_CELLS³ cells grown by one; where that fails no sample of the group can lie
        # in an occupied cell (the group spans at most COARSE_CELLS − 1 cells, so every sample's
        # coarse cell is the first's or its neighbour). The same samples in the same order as
        # testing every candidate, for a fraction of the lookups (docs/field.md)
        # (along each axis a sample moves at most step × the direction's largest component)
        reach = step * max(float(d.detach().abs().max()), 1e-9)
        G = int(math.floor((COARSE_CELLS - 1.01) * float(vox.min()) / reach)) + 1
        coarse = self._coarse_occupancy() if G >= 2 and n_max > G else None
        chunk = max(1, max_candidates // (n_max if coarse is None else -(-n_max // G)))

        def cells(p: torch.Tensor) -> torch.Tensor:   # (..., 3) points → their occupancy cells (clamped)
            return torch.minimum(((p - self.box_min) / vox).long().clamp(min=0), cmax)

        for s in range(0, o.shape[0], chunk):
            sl = slice(s, s + chunk)
            if coarse is None:
                t = t0[sl, None] + (k[None, :] + off[sl]) * step
                m = t < t1[sl, None]
                m &= valid[sl, None]
                c = cells(o[sl, None, :] + t[..., None] * d[sl, None, :])
                m &= occ[(c[..., 0] * Y + c[..., 1]) * Z + c[..., 2]]
                r, j = m.nonzero(as_tuple=True)
                ids_out.append(r + s)
                t_out.append(t[r, j])
                continue
            cx, cy, cz = coarse.shape
            kg = k[::G]
            tg = t0[sl, None] + (kg[None, :] + off[sl]) * step
            mg = tg < t1[sl, None]
            mg &= valid[sl, None]
            cg = torch.div(cells(o[sl, None, :] + tg[..., None] * d[sl, None, :]), COARSE_CELLS, rounding_mode="floor")
            mg &= coarse.reshape(-1)[(cg[..., 0] * cy + cg[..., 1]) * cz + cg[..., 2]]
            r, g = mg.nonzero(as_tuple=True)
            kk = (g[:, None] * G + torch.arange(G, device=o.device)[None, :]).reshape(-1)
            rr = r[:, None].expand(-1, G).reshape(-1)
            inside = kk < n_max
            kk, rr = kk[inside], rr[inside]
            rs = rr + s
            t = t0[rs] + (k[kk] + off[rs, 0]) * step
            m = t < t1[rs]
            c = cells(o[rs] + t[:, None] * d[rs])
            m &= occ[(c[:, 0] * Y + c[:, 1]) * Z + c[:, 2]]
            ids_out.append(rs[m])
            t_out.append(t[m])
        return torch.cat(ids_out), torch.cat(t_out)

    def _coarse_occupancy(self) -> torch.Tensor | None:
        """The occupancy pooled over COARSE_CELLS³ cells and grown by one coarse cell (kept until
        the occupancy changes); None where more than half of it is occupied (before the first
        pruning), where testing groups would save nothing."""
        occ = self.occupancy
        cached = self._coarse
        if cached is None or cached[0] is not occ or cached[1] != occ._version:
            cached = self._coarse = self._pool_occupancy(occ)
        return cached[2] if cached[3] <= 0.5 else None

    @staticmethod
    def _pool_occupancy(occ: torch.Tensor) -> tuple[torch.Tensor, int, torch.Tensor, float]:
        F = COARSE_CELLS
        X, Y, Z = occ.shape
        padded = torch.zeros((-(-X // F) * F, -(-Y // F) * F, -(-Z // F) * F), dtype=torch.bool, device=occ.device)
        padded[:X, :Y, :Z] = occ
        a, b, c = (n // F for n in padded.shape)
        pooled = padded.reshape(a, F, b, F, c, F).any(5).any(3).any(1)
        coarse = _dilate(pooled)
        return occ, occ._version, coarse, float(coarse.float().mean())

    def render(self, rays: RayBundle, jitter: bool = False, generator: torch.Generator | None = None,
               need_losses: bool = False, colour: bool = True) -> dict[str, torch.Tensor]:
        """Volume-render rays. Returns per ray: ``rgb`` (B,3), ``t`` expected depth along the ray,
        ``t_median`` (where transmittance falls below ½), ``opacity`` (objects only, not the
        table), ``valid``, ``on_table``; with ``need_losses`` also ``distortion``, ``entropy``
        (per-ray, mean-reduced by the caller) and ``n_samples``."""
        o, d = rays.origins, rays.dirs
        B = o.shape[0]
        t0, t1, valid, on_table = self.ray_limits(o, d)
        rid, t = self.sample(o, d, t0, t1, valid, jitter, generator)
        step = self.step
        n = rid.shape[0]
        if n:
            pts = o[rid] + t[:, None] * d[rid]
            sd = self.sigma(pts) * step
        else:
            pts = o[:0]
            sd = torch.zeros(0, device=o.device)
        sd64 = sd.double()
        total = torch.zeros(B, dtype=torch.float64, device=o.device).index_add(0, rid, sd64)
        base = torch.cumsum(total, 0) - total
        ex = torch.cumsum(sd64, 0) - sd64 - base[rid]
        trans = torch.exp(-ex).float()
        alpha = 1 - torch.exp(-sd)
        w = trans * alpha
        t_final = torch.exp(-total).float()
        opacity = torch.zeros(B, device=o.device).index_add(0, rid, w)
        t_end = torch.where(valid, t1, t0)
        depth = torch.zeros(B, device=o.device).index_add(0, rid, w * t) + t_final * t_end
        # median depth: first sample after which less than half the light is left
        after = trans * (1 - alpha)
        hit = after.detach() < 0.5
        t_med = t_end.detach().clone()
        if bool(hit.any()):
            t_med = t_med.scatter_reduce(0, rid[hit], t[hit].detach(), reduce="amin", include_self=True)
        out = {"t": depth, "t_median": t_med, "opacity": opacity, "valid": valid, "on_table": on_table,
               "t_end": t_end, "n_samples": torch.tensor(n)}
        if colour:
            rgb = torch.zeros(B, 3, device=o.device)
            keep = (w.detach() > 1e-4).nonzero(as_tuple=True)[0]
            if keep.numel():
                c = self.rgb(pts[keep], d[rid[keep]])
                rgb = rgb.index_add(0, rid[keep], w[keep, None] * c)
            end_xy = o[:, :2] + t_end[:, None] * d[:, :2]
            rgb = rgb + t_final[:, None] * self.table_rgb(end_xy)
            out["rgb"] = rgb
        if need_losses:
            out["distortion"] = _distortion(rid, t, w, t_final, t_end, step, B, t0)
            oc = opacity.clamp(1e-4, 1 - 1e-4)
            out["entropy"] = -(oc * torch.log(oc) + (1 - oc) * torch.log(1 - oc))
        return out


COARSE_CELLS = 4
"""Side of the coarse occupancy's cells, in occupancy cells (FieldModel.sample)."""


def _cell_max(v: torch.Tensor) -> torch.Tensor:
    """(X, Y, Z) vertex values → (X−1, Y−1, Z−1) the largest of each cell's 8 vertices: a
    2×2×2 max pool, one axis at a time (on one CPU thread ~10× faster than ``max_pool3d``)."""
    v = torch.maximum(v[1:], v[:-1])
    v = torch.maximum(v[:, 1:], v[:, :-1])
    return torch.maximum(v[:, :, 1:], v[:, :, :-1])


def _dilate(occ: torch.Tensor) -> torch.Tensor:
    """A bool (X, Y, Z) grid grown by one cell along every axis and diagonal (a 3×3×3 max pool
    with zero padding), one axis at a time."""
    for a in range(3):
        grown = occ.clone()
        n = occ.shape[a]
        if n > 1:
            grown.narrow(a, 1, n - 1).logical_or_(occ.narrow(a, 0, n - 1))
            grown.narrow(a, 0, n - 1).logical_or_(occ.narrow(a, 1, n - 1))
        occ = grown
    return occ


def _distortion(rid, t, w, t_final, t_end, step, B, t0):
    """Mip-NeRF 360 distortion loss per ray, O(samples), on the ray's span normalised to [0, 1]
    (as in the paper; in metric units it overwhelms the photometric loss and makes a ceiling of
    fog at the box's top); the table end is a last sample of zero width carrying the light
    that is left."""
    span = (t_end - t0).clamp(min=1e-6).detach()
    scale_r = (1.0 / span).double()
    m = ((t - t0[rid]).double() * scale_r[rid])
    wd = w.double()
    # exclusive prefix sums within each ray (packed, sorted by ray)
    tot_w = torch.zeros(B, dtype=torch.float64, device=t.device).index_add(0, rid, wd)
    tot_wm = torch.zeros(B, dtype=torch.float64, device=t.device).index_add(0, rid, wd * m)
    base_w = torch.cumsum(tot_w, 0) - tot_w
    base_wm = torch.cumsum(tot_wm, 0) - tot_wm
    W_ex = torch.cumsum(wd, 0) - wd - base_w[rid]
    WM_ex = torch.cumsum(wd * m, 0) - wd * m - base_wm[rid]
    inter = 2 * wd * (m * W_ex - WM_ex)
    intra = wd * wd * (step * scale_r[rid]) / 3.0
    per = torch.zeros(B, dtype=torch.float64, device=t.device).index_add(0, rid, inter + intra)
    me = torch.ones_like(scale_r)
    per = per + 2 * t_final.double() * (me * tot_w - tot_wm)
    return per.float()
