"""The ideal density of the true meshes: the fit's test control.

``σ(x) = σ_max · sigmoid(−sdf(x) / ε)``: solid matter inside each object (and, optionally,
below the table plane), a soft shell of width ~ε at the surface, empty elsewhere. The signed
distance comes from a fine voxel grid in each object's own frame: an inside test by ray parity
(trimesh + Embree) at the nodes, two Euclidean distance transforms, and a one-voxel Gaussian
blur that removes the staircase. Lookups are trilinear, so :meth:`IdealDensity.density` is cheap.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import trimesh
from scipy import ndimage

from fitngp.geometry import invert


def _inside_columns(mesh: trimesh.Trimesh, axes: list[np.ndarray]) -> np.ndarray:
    """Inside test of every grid node by ray parity, one ray per (x, y) column along +z.

    nx·ny rays instead of nx·ny·nz point queries (6 000 instead of 1.1 M for a bolt at 0.2 mm).
    """
    gx, gy = np.meshgrid(axes[0], axes[1], indexing="ij")
    z0 = float(mesh.bounds[0][2]) - 1.0
    origins = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z0)], axis=1)
    dirs = np.tile([0.0, 0.0, 1.0], (len(origins), 1))
    locs, ray_idx, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=True)
    inside = np.zeros((gx.size, len(axes[2])), bool)
    order = np.lexsort((locs[:, 2], ray_idx))
    ray_idx, hz = ray_idx[order], locs[order, 2]
    starts = np.searchsorted(ray_idx, np.arange(gx.size))
    ends = np.searchsorted(ray_idx, np.arange(gx.size), side="right")
    for r in np.nonzero(ends > starts)[0]:
        z = hz[starts[r]:ends[r]]
        inside[r] = (np.searchsorted(z, axes[2]) % 2) == 1
    return inside.reshape(len(axes[0]), len(axes[1]), len(axes[2]))


def mesh_sdf_grid(mesh: trimesh.Trimesh, voxel: float, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """(sdf (nx, ny, nz) float32 metres, negative inside; origin (3,)) of a watertight mesh."""
    lo = mesh.bounds[0] - margin
    hi = mesh.bounds[1] + margin
    # an irrational offset keeps nodes off the (axis-aligned) faces, where parity is ambiguous
    lo = lo - voxel * np.array([0.3183, 0.2718, 0.1414])
    shape = tuple(int(np.ceil((h - l) / voxel)) + 1 for l, h in zip(lo, hi))
    axes = [l + voxel * np.arange(n) for l, n in zip(lo, shape)]
    inside = _inside_columns(mesh, axes)
    d_out = ndimage.distance_transform_edt(~inside) * voxel
    d_in = ndimage.distance_transform_edt(inside) * voxel
    sdf = np.where(inside, -(d_in - 0.5 * voxel), d_out - 0.5 * voxel)
    sdf = ndimage.gaussian_filter(sdf, 1.0)
    return sdf.astype(np.float32), lo


class IdealDensity:
    """A :class:`~fitngp.fitting.density.DensityField` of true meshes (metres) at true poses."""

    def __init__(self, meshes: Sequence[trimesh.Trimesh], base_T_objs: Sequence[np.ndarray],
                 table_z: float | None = None, sigma_max: float = 1e4, eps: float = 2e-4,
                 voxel: float = 2e-4, device: str | torch.device = "cpu"):
        self._device = torch.device(device)
        self.sigma_max = float(sigma_max)
        self.eps = float(eps)
        self.table_z = table_z
        self.voxel = float(voxel)
        cache: dict[int, tuple[torch.Tensor, np.ndarray]] = {}
        self.objects: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]] = []
        for mesh, T in zip(meshes, base_T_objs):
            key = id(mesh)
            if key not in cache:
                sdf, origin = mesh_sdf_grid(mesh, voxel, margin=max(6 * eps, 4 * voxel))
                cache[key] = (torch.as_tensor(sdf, device=self._device), origin)
            sdf_t, origin = cache[key]
            obj_T_base = invert(np.asarray(T, float))
            self.objects.append((sdf_t,
                                 torch.as_tensor(obj_T_base[:3, :3], dtype=torch.float32, device=self._device),
                                 torch.as_tensor(obj_T_base[:3, 3], dtype=torch.float32, device=self._device),
                                 torch.as_tensor(origin, dtype=torch.float32, device=self._device)))

    @property
    def device(self) -> torch.device:
        return self._device

    def sdf(self, points: torch.Tensor) -> torch.Tensor:
        """Signed distance to the nearest object (or the table), m; large outside every grid."""
        pts = points.to(self._device, torch.float32)
        out = torch.full((len(pts),), 1.0, device=self._device)
        for sdf_t, R, t, origin in self.objects:
            n = torch.tensor(sdf_t.shape, device=self._device, dtype=torch.float32)
            # cheap sphere test first: most points of a scene are far from any one object
            centre_obj = origin + 0.5 * (n - 1) * self.voxel
            centre_base = (centre_obj - t) @ R
            rad = 0.5 * float(torch.linalg.norm((n - 1) * self.voxel)) + 1e-6
            near = ((pts - centre_base) ** 2).sum(-1) <= rad * rad
            if not near.any():
                continue
            near_idx = torch.nonzero(near).flatten()
            local = pts[near_idx] @ R.T + t
            u = (local - origin) / self.voxel
            ok = ((u >= 0) & (u <= n - 1)).all(-1)
            if not ok.any():
                continue
            inside = near_idx[ok]
            ui = u[ok]
            i = torch.minimum(ui.floor().clamp_min(0), n - 2)
            f = ui - i
            il = i.long()
            acc = torch.zeros(len(ui), device=self._device)
            for a in (0, 1):
                for b in (0, 1):
                    for c in (0, 1):
                        wgt = ((f[:, 0] if a else 1 - f[:, 0]) * (f[:, 1] if b else 1 - f[:, 1])
                               * (f[:, 2] if c else 1 - f[:, 2]))
                        acc += wgt * sdf_t[il[:, 0] + a, il[:, 1] + b, il[:, 2] + c]
            out[inside] = torch.minimum(out[inside], acc)
        if self.table_z is not None:
            out = torch.minimum(out, pts[:, 2] - float(self.table_z))
        return out

    def density(self, points: torch.Tensor) -> torch.Tensor:
        """(N, 3) float32 metres → (N,) σ in 1/m."""
        with torch.no_grad():
            return self.sigma_max * torch.sigmoid(-self.sdf(points) / self.eps)
