"""Object models: surface samples with outward normals, from any mesh trimesh reads.

A model lives in its canonical frame (docs/dev/CONTRACTS.md: symmetry axis = z, origin = the
part's centre), which :func:`canonical_frame` computes from the mesh as its file gives it: a CAD
export's origin may be anywhere and its symmetry axis any direction (the catalogue states the
axis in the file's frame). ``ObjectModel.file_T_model`` maps the canonical frame into the file's
(identity for the shipped meshes, which are canonical already), so a pose of the model
(``base_T_obj``, canonical) is reported in the file's own frame as
``base_T_obj @ inv(file_T_model)`` (:meth:`ObjectModel.to_file_frame`).
:func:`model_from_mesh` checks that the declared symmetry really maps the surface onto itself
about the canonical origin and axis.

Normals: a mesh's face winding is only trusted when the mesh is watertight and consistently
wound (then the sign comes from the enclosed volume). Otherwise every sample's normal is
oriented by ray parity: a ray leaving a point along its outward normal crosses the surface an
even number of times; 5 rays per sample vote, so a missing face or a flipped triangle does not
flip the answer. (Comparing with the centroid is wrong for a nut: its hole's normals point at
the axis.)

Hidden surface: a model's fitness samples are drawn where a camera can see. The bore of a tube
lying on the table, or the blind end of a deep hole, is seen from no camera of the scan: the field
cannot clear it, and a fitness that counts it scores the right part below a wrong one (on the
realistic suite's r6 an aluminium spacer's bore, 32 % of its surface, read more matter 1 mm inside
the bore than 1 mm inside the wall, and an M6 bolt won its place). Each candidate sample's
*openness* is the fraction of the directions of its outward hemisphere along which a ray leaves
the mesh without meeting it again (:func:`surface_openness`); a candidate is kept with probability
``min(1, openness / openness_tau)`` (:data:`OPENNESS_TAU`). The kept samples are still i.i.d.
(from the thinned density), so prefixes stay uniform subsets; a part whose every sample is open
(a washer, a bolt, a bracket) keeps exactly the samples it had without the rule.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from fitngp.fitting.symmetry import Symmetry, parse_symmetry

OPENNESS_TAU = 0.5
"""A surface sample is kept with probability min(1, openness / OPENNESS_TAU) (module doc): a nut's
hole (openness 0.3-0.5 at its middle) keeps most of its samples, a lying spacer's bore (0.03-0.3)
few; 0 turns the rule off."""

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
    file_T_model: np.ndarray = field(default_factory=lambda: np.eye(4))  # canonical frame in the file's

    def to_file_frame(self, base_T_obj: np.ndarray) -> np.ndarray:
        """The pose of the mesh FILE's frame for a pose ``base_T_obj`` of the (canonical) model."""
        return np.asarray(base_T_obj, float) @ np.linalg.inv(self.file_T_model)

    def from_file_frame(self, base_T_file: np.ndarray) -> np.ndarray:
        """The (canonical) model's pose for a pose of the mesh file's frame."""
        return np.asarray(base_T_file, float) @ self.file_T_model

    @property
    def solid(self) -> trimesh.Trimesh:
        """The mesh where it is watertight, else its convex hull: what has an inside (cached)."""
        if "solid" not in self.meta:
            self.meta["solid"] = self.mesh if self.mesh.is_watertight else self.mesh.convex_hull
        return self.meta["solid"]

    @property
    def volume_mm3(self) -> float:
        """Enclosed volume (convex hull's for an open mesh), mm³."""
        return float(abs(self.solid.volume)) * 1e9

    @property
    def area_mm2(self) -> float:
        """Surface area of the mesh, mm²."""
        return float(self.mesh.area) * 1e6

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


def _sphere_directions(k: int) -> np.ndarray:
    """(k, 3) near-uniform unit directions over the sphere (a Fibonacci lattice)."""
    i = np.arange(k) + 0.5
    z = 1.0 - 2.0 * i / k
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    a = np.pi * (1.0 + 5.0 ** 0.5) * i
    return np.stack([r * np.cos(a), r * np.sin(a), z], axis=1)


def surface_openness(mesh: trimesh.Trimesh, points: np.ndarray, normals: np.ndarray,
                     directions: int = 128) -> np.ndarray:
    """(N,) for each surface point, the fraction of its outward hemisphere's directions along which
    a ray leaves ``mesh`` without meeting it again: ~0.5-1 on convex faces, near 0 deep in a bore."""
    P = np.asarray(points, float)
    N = np.asarray(normals, float)
    if len(P) == 0:
        return np.zeros(0)
    D = _sphere_directions(directions)
    cos = N @ D.T
    front = cos > 0.05   # grazing directions say nothing (a ray along the face hits its own edge)
    pi, di = np.nonzero(front)
    eps = 1e-4 * max(float(mesh.scale), 1e-6)
    hit = mesh.ray.intersects_any(P[pi] + eps * N[pi], D[di])
    escaped = np.zeros(front.shape)
    escaped[pi, di] = ~hit
    return escaped.sum(axis=1) / np.maximum(front.sum(axis=1), 1)


def sample_open_surface(mesh: trimesh.Trimesh, n: int, seed: int = 0, tau: float = OPENNESS_TAU,
                        max_rounds: int = 8) -> tuple[np.ndarray, np.ndarray, int, float]:
    """``n`` samples of the surface a camera can see (module doc): (points, normals, flipped, the
    fraction of area-weighted candidates kept). The first round's candidates are
    :func:`sample_surface`'s, so a mesh with no hidden surface gets exactly those."""
    if tau <= 0:
        pts, nrm, flipped = sample_surface(mesh, n, seed=seed)
        return pts, nrm, flipped, 1.0
    rng = np.random.default_rng(seed + 104729)
    kept_p, kept_n, flipped, drawn, kept = [], [], 0, 0, 0
    for k in range(max_rounds):
        pts, nrm, fl = sample_surface(mesh, n, seed=seed if k == 0 else seed + 7 * k + 1)
        keep = rng.random(len(pts)) < np.clip(surface_openness(mesh, pts, nrm) / tau, 0.0, 1.0)
        kept_p.append(pts[keep])
        kept_n.append(nrm[keep])
        if k == 0:   # the normals' repair, as the samples without the rule would report it
            flipped = fl
        drawn += len(pts)
        kept += int(keep.sum())
        if kept >= n:
            break
    P, N = np.concatenate(kept_p)[:n], np.concatenate(kept_n)[:n]
    if len(P) < n:   # all but hidden (a closed shell seen from inside?): take the rest as drawn
        extra, extra_n, _ = sample_surface(mesh, n - len(P), seed=seed + 99991)
        P, N = np.concatenate([P, extra]), np.concatenate([N, extra_n])
    return P, N, flipped, kept / max(drawn, 1)


def _symmetry_residual(points: np.ndarray, check: np.ndarray, G: np.ndarray) -> tuple[float, float]:
    """(worst mean NN distance of g·points to check, baseline mean NN distance points→check)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(check)
    base = float(tree.query(points)[0].mean())
    worst = 0.0
    for g in G:
        worst = max(worst, float(tree.query(points @ g.T)[0].mean()))
    return worst, base


def _perpendicular(a: np.ndarray) -> np.ndarray:
    """A unit vector normal to ``a``: the file's x (or y) made orthogonal to it."""
    for e in (np.array([1.0, 0, 0]), np.array([0, 1.0, 0])):
        x = e - a * float(e @ a)
        if np.linalg.norm(x) > 0.3:
            return x / np.linalg.norm(x)
    raise AssertionError("unreachable")  # pragma: no cover


def canonical_frame(mesh: trimesh.Trimesh, symmetry: Symmetry, axis: np.ndarray | None = None,
                    seed: int = 0) -> np.ndarray:
    """``file_T_model``: the canonical frame of a mesh (metres, in its file's frame).

    z is the symmetry ``axis`` (a direction in the file's frame; the file's z when None). The
    origin is on that axis — through the surface's area centroid, which a rotationally symmetric
    part has on its axis — at the middle of the part's extent along it. A part without symmetry
    takes the axes of its smallest oriented bounding box (:func:`_box_axes`) and that box's centre,
    so that its box is tight however the CAD file turned it: the clutter round a hypothesis and the
    overlap between two are read in that box (``clutter``, ``results``). For dihedral:N the x axis is
    the in-plane direction about which the half-turn maps the part onto itself (searched).
    Already canonical meshes (the shipped ones) give the identity exactly.
    """
    v = np.asarray(mesh.vertices, float)
    size = float(np.max(np.ptp(v, axis=0)))
    R = np.eye(3)
    if symmetry.kind != "none" or axis is not None:
        a = np.array([0.0, 0.0, 1.0]) if axis is None else np.asarray(axis, float)
        a = a / np.linalg.norm(a)
        if np.allclose(a, [0, 0, 1], atol=1e-9):
            R = np.eye(3)
        else:
            x = _perpendicular(a)
            R = np.c_[x, np.cross(a, x), a]
    if symmetry.kind == "none" and axis is None:
        R = _box_axes(mesh)
    local = v @ R  # coordinates along the frame's axes
    if symmetry.kind == "none":
        c_local = (local.min(axis=0) + local.max(axis=0)) / 2
    else:
        tri = mesh.triangles_center @ R
        w = np.asarray(mesh.area_faces, float)
        c_local = np.empty(3)
        c_local[:2] = (tri[:, :2] * w[:, None]).sum(axis=0) / w.sum()
        c_local[2] = (local[:, 2].min() + local[:, 2].max()) / 2
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = R @ c_local
    if symmetry.kind == "dihedral":
        T = _dihedral_x(mesh, T, symmetry, seed)
    if np.allclose(T, np.eye(4), atol=1e-7 * max(size, 1e-9), rtol=0):
        return np.eye(4)
    return T


def _box_axes(mesh: trimesh.Trimesh, keep: float = 1.1) -> np.ndarray:
    """The axes (columns, in the file's frame) of the mesh's smallest oriented bounding box, as the
    proper rotation nearest the file's own axes (of the 24 that the box's axes allow), so that a
    mesh already square to its axes keeps them: the identity whenever the file's axis-aligned box
    is at most ``keep`` × the oriented box's volume."""
    from trimesh.bounds import oriented_bounds

    to_box, ext = oriented_bounds(mesh)
    if float(np.prod(mesh.extents)) <= keep * float(np.prod(ext)):
        return np.eye(3)
    R_box = np.linalg.inv(to_box)[:3, :3]
    best, best_tr = np.eye(3), -np.inf
    for perm in ((0, 1, 2), (1, 2, 0), (2, 0, 1), (0, 2, 1), (2, 1, 0), (1, 0, 2)):
        for signs in np.ndindex(2, 2, 2):
            P = np.zeros((3, 3))
            P[list(perm), [0, 1, 2]] = np.where(np.array(signs) == 0, 1.0, -1.0)
            R = R_box @ P
            if np.linalg.det(R) > 0 and np.trace(R) > best_tr:
                best, best_tr = R, float(np.trace(R))
    return best


def _dihedral_x(mesh: trimesh.Trimesh, T: np.ndarray, symmetry: Symmetry, seed: int) -> np.ndarray:
    """Turn the frame about z so that the group's half-turn (about x) maps the part onto itself."""
    pts, _, _ = sample_surface(mesh, 1500, seed=seed + 3, check_normals=False)
    local = (np.asarray(pts, float) - T[:3, 3]) @ T[:3, :3]
    from scipy.spatial import cKDTree

    tree = cKDTree(local)
    n = max(int(symmetry.name.split(":")[1]), 1) if ":" in symmetry.name else 1

    def cost(phi: float) -> float:
        c, s = np.cos(phi), np.sin(phi)
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        flip = Rz @ np.diag([1.0, -1.0, -1.0]) @ Rz.T
        return float(tree.query(local @ flip.T)[0].mean())

    other, _, _ = sample_surface(mesh, 1500, seed=seed + 4, check_normals=False)
    noise = float(tree.query((np.asarray(other, float) - T[:3, 3]) @ T[:3, :3])[0].mean())
    if cost(0.0) <= 1.5 * noise:  # x already lies on a half-turn axis (the shipped nuts: a corner on x)
        return T
    phis = np.radians(np.arange(0.0, 180.0 / n, 0.25))
    best = float(phis[int(np.argmin([cost(p) for p in phis]))])
    c, s = np.cos(best), np.sin(best)
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return out


def model_from_mesh(mesh: trimesh.Trimesh, name: str, symmetry: Symmetry | str = "none", *,
                    units_to_m: float = 1.0, n_points: int = 1280, seed: int = 0, source: str = "",
                    check_symmetry: bool = True, axis: np.ndarray | Sequence[float] | None = None,
                    openness_tau: float = OPENNESS_TAU) -> ObjectModel:
    """An :class:`ObjectModel` from a mesh in any units (``units_to_m`` converts to metres).

    Its ``points`` are drawn from the surface a camera can see (``openness_tau``, module doc);
    ``meta["open_fraction"]`` is the fraction of the area-weighted candidates kept.

    The mesh may be in any frame (``axis``: the symmetry axis in it, default its z): the model is
    moved into its canonical frame (:func:`canonical_frame`; ``ObjectModel.file_T_model``).

    Raises :class:`ModelError` (with the offending field: mesh, units, symmetry, axis) when the mesh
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
    if axis is not None:
        axis = np.asarray(axis, float)
        if axis.shape != (3,) or not np.isfinite(axis).all() or np.linalg.norm(axis) < 1e-9:
            raise ModelError("axis", f"expected a direction [x, y, z] in the mesh file's frame, got {axis.tolist()}")
        if symmetry.kind == "none":
            raise ModelError("axis", "a part with symmetry 'none' has no symmetry axis; remove 'axis' or "
                             "give its symmetry")
    file_T_model = canonical_frame(mesh, symmetry, axis, seed)
    if not np.array_equal(file_T_model, np.eye(4)):
        mesh.apply_transform(np.linalg.inv(file_T_model))
    pts, nrm, flipped, open_fraction = sample_open_surface(mesh, n_points, seed=seed, tau=openness_tau)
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
            about = "its centre and z axis" if axis is None else f"its centre and the axis {np.round(axis, 4).tolist()}"
            raise ModelError("symmetry", f"the mesh is not {symmetry.name}-symmetric about {about} "
                             f"(surface moves {worst * 1000:.2f} mm on average under the group, "
                             f"sampling noise {base * 1000:.2f} mm); check the symmetry and the axis "
                             f"(a direction in the mesh file's frame)")
    return ObjectModel(name=name, symmetry=symmetry, mesh=mesh, points=pts, normals=nrm, diameter=diameter,
                       extents=np.asarray(mesh.extents, float), source=source, normals_flipped=flipped,
                       file_T_model=file_T_model, meta={"open_fraction": open_fraction})


def load_model(path: str | Path, name: str | None = None, symmetry: Symmetry | str = "none", units: str = "mm",
               n_points: int = 1280, seed: int = 0, axis: np.ndarray | Sequence[float] | None = None) -> ObjectModel:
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
                           n_points=n_points, seed=seed, source=str(path), axis=axis)
