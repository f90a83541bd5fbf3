"""Object models: surface samples with outward normals, from any mesh trimesh reads.

A model lives in its own frame: the mesh's coordinates converted to metres, origin and axes as
in the file (``base_T_obj`` maps these into the base frame). The shipped meshes are already in
the canonical frame of docs/dev/CONTRACTS.md (symmetry axis = z, origin = centre of the
axis-aligned bounding box); :func:`model_from_mesh` checks that the declared symmetry really
maps the surface onto itself about that origin.

Normals: a mesh's face winding is only trusted when the mesh is watertight and consistently
wound (then the sign comes from the enclosed volume). Otherwise every sample's normal is
oriented by ray parity: a ray leaving a point along its outward normal crosses the surface an
even number of times; 5 rays per sample vote, so a missing face or a flipped triangle does not
flip the answer. (Comparing with the centroid is wrong for a nut: its hole's normals point at
the axis.)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from fitngp.fitting.symmetry import Symmetry, parse_symmetry

UNITS_TO_M = {"m": 1.0, "cm": 0.01, "mm": 0.001, "um": 1e-6, "in": 0.0254}


class ModelError(ValueError):
    """A mesh cannot be used as an object model; the message says why and names the field."""

    def __init__(self, field_name: str, message: str):
        self.field = field_name
        super().__init__(message)


@dataclass
class ObjectModel:
    """A rigid object model.

    ``points``/``normals``: (N, 3) float32, metres, model frame; normals are unit and outward.
    ``diameter``: largest distance between two surface points, m. ``extents``: AABB size, m.
    """

    name: str
    symmetry: Symmetry
    mesh: trimesh.Trimesh
    points: np.ndarray
    normals: np.ndarray
    diameter: float
    extents: np.ndarray
    source: str = ""
    normals_flipped: int = 0
    meta: dict = field(default_factory=dict)

    @property
    def volume_mm3(self) -> float:
        """Enclosed volume (convex hull's for an open mesh), mm³."""
        m = self.mesh if self.mesh.is_watertight else self.mesh.convex_hull
        return float(abs(m.volume)) * 1e9

    @property
    def radius(self) -> float:
        """Largest distance of a surface point from the model origin, m."""
        return float(np.linalg.norm(self.mesh.vertices, axis=1).max())


def _ray_parity_outward(mesh: trimesh.Trimesh, points: np.ndarray, normals: np.ndarray,
                        rays_per_point: int = 5) -> np.ndarray:
    """(N,) bool: True where ``normals`` point outward by a vote of ray-parity tests."""
    n = len(points)
    eps = 1e-5 * max(float(mesh.scale), 1e-6)
    # directions in a 35° cone around the normal (the first one is the normal itself)
    helper = np.where(np.abs(normals[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    u = np.cross(normals, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(normals, u)
    dirs = [normals]
    tilt = np.tan(np.radians(35.0))
    for k in range(rays_per_point - 1):
        a = 2 * np.pi * k / max(rays_per_point - 1, 1) + 0.3
        d = normals + tilt * (np.cos(a) * u + np.sin(a) * v)
        dirs.append(d / np.linalg.norm(d, axis=1, keepdims=True))
    D = np.concatenate(dirs)
    O = np.tile(points, (rays_per_point, 1)) + eps * np.tile(normals, (rays_per_point, 1))
    _, index_ray, _ = mesh.ray.intersects_location(O, D, multiple_hits=True)
    hits = np.bincount(index_ray, minlength=len(D)).reshape(rays_per_point, n)
    even = (hits % 2 == 0).sum(axis=0)
    return even * 2 > rays_per_point


def sample_surface(mesh: trimesh.Trimesh, n: int, seed: int = 0, check_normals: bool | None = None,
                   ) -> tuple[np.ndarray, np.ndarray, int]:
    """``n`` area-weighted samples with outward normals: (points, normals, how many were flipped)."""
    pts, face_idx = trimesh.sample.sample_surface(mesh, n, seed=seed)
    nrm = np.asarray(mesh.face_normals[face_idx], float)
    trusted = mesh.is_watertight and mesh.is_winding_consistent
    if check_normals is None:
        check_normals = not trusted
    flipped = 0
    if trusted and mesh.volume < 0:
        nrm = -nrm
        flipped = len(nrm)
    if check_normals:
        outward = _ray_parity_outward(mesh, pts, nrm)
        flipped = int((~outward).sum())
        nrm = np.where(outward[:, None], nrm, -nrm)
    return pts.astype(np.float32), nrm.astype(np.float32), flipped


def _symmetry_residual(points: np.ndarray, check: np.ndarray, G: np.ndarray) -> tuple[float, float]:
    """(worst mean NN distance of g·points to check, baseline mean NN distance points→check)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(check)
    base = float(tree.query(points)[0].mean())
    worst = 0.0
    for g in G:
        worst = max(worst, float(tree.query(points @ g.T)[0].mean()))
    return worst, base


def model_from_mesh(mesh: trimesh.Trimesh, name: str, symmetry: Symmetry | str = "none", *,
                    units_to_m: float = 1.0, n_points: int = 1280, seed: int = 0, source: str = "",
                    check_symmetry: bool = True) -> ObjectModel:
    """An :class:`ObjectModel` from a mesh in any units (``units_to_m`` converts to metres).

    Raises :class:`ModelError` (with the offending field: mesh, units, symmetry) when the mesh
    has no faces or no area, when its size is implausible for a part on a table (under 0.5 mm
    or over 2 m: usually wrong units), or when the declared symmetry does not map it onto itself.
    """
    if isinstance(symmetry, str):
        try:
            symmetry = parse_symmetry(symmetry)
        except ValueError as e:
            raise ModelError("symmetry", str(e)) from None
    if not isinstance(mesh, trimesh.Trimesh):
        raise ModelError("mesh", f"not a triangle mesh ({type(mesh).__name__})")
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise ModelError("mesh", "the mesh has no faces (a point cloud or an empty file?)")
    mesh = mesh.copy()
    mesh.apply_scale(units_to_m)
    if not np.isfinite(mesh.vertices).all() or mesh.area <= 0:
        raise ModelError("mesh", "the mesh has no surface area (degenerate triangles only?)")
    ext = np.asarray(mesh.extents, float)
    size = float(ext.max())
    if size > 2.0 or size < 5e-4:
        raise ModelError("units", f"the model would be {size:.4g} m across in these units; "
                         f"the units are probably wrong (is the mesh in mm?)")
    pts, nrm, flipped = sample_surface(mesh, n_points, seed=seed)
    try:
        hull = mesh.convex_hull.vertices
    except Exception:  # qhull on a degenerate (flat) mesh
        hull = mesh.vertices
    from scipy.spatial.distance import pdist

    hv = np.asarray(hull)
    if len(hv) > 3000:
        hv = hv[np.random.default_rng(0).choice(len(hv), 3000, replace=False)]
    diameter = float(pdist(hv).max()) if len(hv) > 1 else 0.0
    if check_symmetry and symmetry.kind != "none":
        check_pts, _, _ = sample_surface(mesh, 4 * n_points, seed=seed + 1, check_normals=False)
        worst, base = _symmetry_residual(pts, check_pts, symmetry.generators())
        if worst > 3.0 * base + 1e-4 * diameter:
            raise ModelError("symmetry", f"the mesh is not {symmetry.name}-symmetric about its origin and z "
                             f"axis (surface moves {worst * 1000:.2f} mm on average under the group, "
                             f"sampling noise {base * 1000:.2f} mm); check the symmetry and the mesh's frame")
    return ObjectModel(name=name, symmetry=symmetry, mesh=mesh, points=pts, normals=nrm, diameter=diameter,
                       extents=ext, source=source, normals_flipped=flipped)


def load_model(path: str | Path, name: str | None = None, symmetry: Symmetry | str = "none", units: str = "mm",
               n_points: int = 1280, seed: int = 0) -> ObjectModel:
    """Read a mesh file (any format trimesh reads) in ``units`` as an :class:`ObjectModel`."""
    path = Path(path)
    if units not in UNITS_TO_M:
        raise ModelError("units", f"unknown units {units!r}; allowed: {', '.join(UNITS_TO_M)}")
    if not path.is_file():
        raise ModelError("mesh", f"{path}: no such mesh file")
    try:
        loaded = trimesh.load(path, force="mesh", process=True)
    except Exception as e:  # trimesh raises many kinds on a bad file
        raise ModelError("mesh", f"{path}: trimesh cannot read it ({e})") from None
    if not isinstance(loaded, trimesh.Trimesh):
        raise ModelError("mesh", f"{path}: no triangle mesh in the file")
    return model_from_mesh(loaded, name or path.stem, symmetry, units_to_m=UNITS_TO_M[units],
                           n_points=n_points, seed=seed, source=str(path))
