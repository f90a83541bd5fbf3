"""Dense voxel grids with trilinear lookups, the field's representation.

Why a dense grid and not a hash grid: on 2 CPU cores a pure-PyTorch multiresolution hash grid
with tiny MLPs ran ~900 rays/s (13 µs per sample, forward + backward); a dense grid with a
manual 8-corner gather on a channels-last table ran 20–26k rays/s, and the gather beat
``F.grid_sample`` ~1.8× (docs/field.md, /work/shared/PROBES.md). The table is stored flat as
(X·Y·Z, C) so one ``index_select`` fetches all channels of a corner at once; its backward is
one ``index_add`` into a dense gradient, which fused Adam then updates.
"""

from __future__ import annotations

import math

import torch
from torch import nn

# corner offsets (dx, dy, dz) in the order the weights below are built
_CORNERS = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=torch.long)


def grid_shape(box_min: torch.Tensor, box_max: torch.Tensor, voxel: float) -> tuple[int, int, int]:
    """Vertices per axis so that the voxel along each axis is at most ``voxel``."""
    ext = (box_max - box_min).tolist()
    return tuple(max(2, int(math.ceil(e / voxel - 1e-6)) + 1) for e in ext)  # type: ignore[return-value]


class DenseGrid(nn.Module):
    """A C-channel grid of values at the vertices of a regular lattice over a box.

    ``data``: (X·Y·Z, C) float32 parameter, vertex (i, j, k) at row ``(i·Y + j)·Z + k``.
    Points outside the box are clamped to its faces (callers only query inside).
    """

    box_min: torch.Tensor  # buffers, registered in __init__
    box_max: torch.Tensor

    def __init__(self, box_min: torch.Tensor, box_max: torch.Tensor, voxel: float, channels: int,
                 init: float = 0.0, init_std: float = 0.0, device: torch.device | str = "cpu"):
        super().__init__()
        self.register_buffer("box_min", box_min.detach().to(device, torch.float32).clone())
        self.register_buffer("box_max", box_max.detach().to(device, torch.float32).clone())
        self.shape = grid_shape(self.box_min, self.box_max, voxel)
        self.channels = channels
        n = self.shape[0] * self.shape[1] * self.shape[2]
        data = torch.full((n, channels), float(init), device=device)
        if init_std > 0:
            data += init_std * torch.randn_like(data)
        self.data = nn.Parameter(data)

    # ------------------------------------------------------------------------------------------
    @property
    def voxel(self) -> torch.Tensor:
        """(3,) voxel edge per axis, m."""
        return (self.box_max - self.box_min) / (torch.tensor(self.shape, device=self.box_min.device) - 1)

    def _corners(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, 8) flat corner indices and (N, 8) trilinear weights."""
        X, Y, Z = self.shape
        hi = torch.tensor([X - 1, Y - 1, Z - 1], device=points.device, dtype=points.dtype)
        u = ((points - self.box_min) / self.voxel).clamp(min=torch.zeros_like(hi), max=hi - 1e-4)
        i0 = u.floor()
        f = u - i0
        i0 = i0.long()
        base = (i0[:, 0] * Y + i0[:, 1]) * Z + i0[:, 2]
        off = _CORNERS.to(points.device)
        flat_off = (off[:, 0] * Y + off[:, 1]) * Z + off[:, 2]
        idx = base[:, None] + flat_off[None, :]
        fx, fy, fz = f[:, 0:1], f[:, 1:2], f[:, 2:3]
        wx = torch.cat([1 - fx, fx], 1)
        wy = torch.cat([1 - fy, fy], 1)
        wz = torch.cat([1 - fz, fz], 1)
        w = (wx[:, :, None, None] * wy[:, None, :, None] * wz[:, None, None, :]).reshape(-1, 8)
        return idx, w

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """(N, 3) metres → (N, C) trilinear interpolation."""
        idx, w = self._corners(points)
        return _weighted_rows(self.data, idx, w)

    def vertex_values(self) -> torch.Tensor:
        """(X, Y, Z, C) view of the table."""
        return self.data.view(*self.shape, self.channels)

    def vertex_points(self) -> torch.Tensor:
        """(X·Y·Z, 3) positions of the vertices, m (row order of ``data``)."""
        axes = [torch.linspace(float(self.box_min[a]), float(self.box_max[a]), self.shape[a],
                               device=self.box_min.device) for a in range(3)]
        g = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)
        return g.reshape(-1, 3)

    @torch.no_grad()
    def resampled(self, voxel: float) -> DenseGrid:
        """A new grid over the same box at ``voxel`` with values trilinearly resampled from this one."""
        g = DenseGrid(self.box_min, self.box_max, voxel, self.channels, device=self.box_min.device)
        pts = g.vertex_points()
        out = torch.empty_like(g.data)
        for s in range(0, pts.shape[0], 1 << 18):
            out[s:s + (1 << 18)] = self(pts[s:s + (1 << 18)])
        g.data.data.copy_(out)
        return g


class Texture2D(nn.Module):
    """A C-channel bilinear texture over the rectangle [x0, x1] × [y0, y1] (the table plane)."""

    xy_min: torch.Tensor  # buffers, registered in __init__
    xy_max: torch.Tensor

    def __init__(self, xy_min: torch.Tensor, xy_max: torch.Tensor, texel: float, channels: int = 3,
                 init: float = 0.0, device: torch.device | str = "cpu"):
        super().__init__()
        self.register_buffer("xy_min", xy_min.detach().to(device, torch.float32).clone())
        self.register_buffer("xy_max", xy_max.detach().to(device, torch.float32).clone())
        ext = (self.xy_max - self.xy_min).tolist()
        self.shape = tuple(max(2, int(math.ceil(e / texel - 1e-6)) + 1) for e in ext)
        self.channels = channels
        self.data = nn.Parameter(torch.full((self.shape[0] * self.shape[1], channels), float(init), device=device))

    def forward(self, xy: torch.Tensor) -> torch.Tensor:
        X, Y = self.shape
        step = (self.xy_max - self.xy_min) / (torch.tensor(self.shape, device=xy.device) - 1)
        hi = torch.tensor([X - 1, Y - 1], device=xy.device, dtype=xy.dtype)
        u = ((xy - self.xy_min) / step).clamp(min=torch.zeros_like(hi), max=hi - 1e-4)
        i0 = u.floor()
        f = u - i0
        i0 = i0.long()
        base = i0[:, 0] * Y + i0[:, 1]
        idx = torch.stack([base, base + 1, base + Y, base + Y + 1], 1)
        fx, fy = f[:, 0:1], f[:, 1:2]
        w = torch.cat([(1 - fx) * (1 - fy), (1 - fx) * fy, fx * (1 - fy), fx * fy], 1)
        # embedding_bag here took 10.2 ms forward + backward for 4096 points on the 0.5 mm level
        # against 4.7 ms (one CPU thread): its backward sorts the indices
        return _weighted_rows(self.data, idx, w)


def _weighted_rows(data: torch.Tensor, idx: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """(N, C): for each point the rows ``idx`` (N, K) of the flat table ``data`` weighted by ``w``
    (N, K) and summed; its backward is one ``index_add`` into a dense gradient.

    Forward + backward, 40k points × 12 channels × 8 corners on this CPU: this 106 ms, bmm 122 ms,
    embedding_bag 102 ms in isolation but its backward sorts the indices (2× slower inside a
    training step), a custom autograd.Function 97 ms."""
    vals = data.index_select(0, idx.reshape(-1)).view(idx.shape[0], idx.shape[1], data.shape[1])
    return (vals * w[:, :, None]).sum(1)
