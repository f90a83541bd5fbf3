"""Where to put the hypotheses: proposals of object locations.

Two sources:

- :func:`propose_from_density` (the default, no learned detector): bake the field's density
  over the search box above the table plane, threshold the occupancy, and label the connected
  clusters (26-connected, ``scipy.ndimage.label``). Every cluster is a proposal with its centre
  (the centre of its bounding box: for a part lying on the table that is where the model's AABB
  centre lies), its extent and its volume. Which model is where is decided later, by fitness.
  Parts that touch are one cluster, whose centre may lie in neither: each cluster also carries
  *seeds*, the k-means centres of its matter for k = 2 … ``seeds``, where the fit starts the
  hypotheses of models smaller than the cluster as well.
- :func:`propose_from_view` (the paper's): a reference view, an instance mask per object (from
  a file, or any :class:`Segmenter`), a depth map rendered from the field for that view; the
  centre of mass of each mask's back-projected points is the proposal.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from scipy import ndimage

from fitngp.camera import Intrinsics
from fitngp.fitting.bake import bake_density
from fitngp.fitting.density import DensityField
from fitngp.fitting.fitness import occupancy


@dataclass
class Proposal:
    """A place where an object probably is. ``centre``: (3,) m, base frame."""

    centre: np.ndarray
    extent: np.ndarray = field(default_factory=lambda: np.zeros(3))   # AABB size of the cluster, m
    volume_mm3: float = 0.0
    source: str = "density"
    label: int = 0
    mask_pixels: int = 0
    seeds: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (k, 3) more starts in the cluster, m

    def to_json(self) -> dict:
        return {"centre_m": [float(v) for v in self.centre], "extent_m": [float(v) for v in self.extent],
                "volume_mm3": float(self.volume_mm3), "source": self.source, "label": int(self.label),
                "seeds_m": [[round(float(v), 6) for v in s] for s in self.seeds]}


def cluster_seeds(points: np.ndarray, k_max: int, cap: int = 20000) -> np.ndarray:
    """(Σ k, 3) the k-means centres of ``points`` (N, 3) for k = 2 … ``k_max`` (deterministic).

    Two touching parts are one cluster whose centre lies between them; the 2-means centres lie
    one in each (a larger part and a small one beside it: the centres of the two halves of the
    mass), and 3 and 4 means cover three parts, or an L bracket's arms.
    """
    from scipy.cluster.vq import kmeans2

    points = np.asarray(points, float)
    if k_max < 2 or len(points) < 2 * k_max:
        return np.zeros((0, 3))
    if len(points) > cap:
        points = points[np.random.default_rng(0).choice(len(points), cap, replace=False)]
    out = []
    for k in range(2, k_max + 1):
        c, lab = kmeans2(points, k, minit="++", rng=np.random.default_rng(k), iter=20)
        out.extend(c[np.bincount(lab, minlength=k) > 0])
    return np.asarray(out, float)


def estimate_table_z(field_: DensityField, box_min: np.ndarray, box_max: np.ndarray, voxel: float,
                     beta_len: float, occupied: float = 0.5) -> float | None:
    """The table plane: the top of the highest z-slice of the box that is mostly matter, m.

    Returns None when no slice is more than half occupied (no table in the box).
    """
    sigma, origin = bake_density(field_, box_min, box_max, voxel)
    s = occupancy(sigma, beta_len)
    frac = (s > occupied).float().mean(dim=(0, 1)).cpu().numpy()
    full = np.nonzero(frac > 0.5)[0]
    if len(full) == 0:
        return None
    k = int(full.max())
    # sub-voxel: where the column-median occupancy crosses the threshold above slice k
    med = s.flatten(0, 1).median(dim=0).values.cpu().numpy()
    z = origin[2] + k * voxel
    if k + 1 < len(med) and med[k] > occupied > med[k + 1]:
        z += voxel * (med[k] - occupied) / (med[k] - med[k + 1])
    return float(z)


def propose_from_density(field_: DensityField, box_min: np.ndarray, box_max: np.ndarray, table_z: float,
                         voxel: float = 0.001, beta_len: float = 0.001, occupied: float = 0.5,
                         clearance: float = 0.0006, min_volume_mm3: float = 20.0, merge: float = 0.0,
                         seeds: int = 0) -> tuple[list[Proposal], list[Proposal]]:
    """Occupied clusters above the table plane: (proposals, rejected small clusters).

    ``box_min``/``box_max``: the search box (base frame, m); only matter higher than
    ``table_z + clearance`` counts. Clusters under ``min_volume_mm3`` are returned apart (noise,
    fog), so a report can say what was ignored. ``merge`` (m): occupied cells closer than this
    belong to one cluster (a part whose field came out in fragments — thin walls, a dark or shiny
    face — is one proposal, not several too small for its model); 0 merges only touching cells.
    ``seeds``: each proposal's :attr:`Proposal.seeds` are its cluster's k-means centres for
    k = 2 … ``seeds`` (:func:`cluster_seeds`; 0 or 1: none).
    """
    box_min = np.asarray(box_min, float).copy()
    box_max = np.asarray(box_max, float)
    box_min[2] = max(box_min[2], table_z + clearance)
    if box_max[2] <= box_min[2]:
        raise ValueError("the search box lies below the table plane")
    sigma, origin = bake_density(field_, box_min, box_max, voxel)
    occ = (occupancy(sigma, beta_len) > occupied).cpu().numpy()
    if merge > 0:
        r = max(1, int(round(merge / voxel / 2)))  # each fragment grows by half the gap
        ball = np.linalg.norm(np.mgrid[-r:r + 1, -r:r + 1, -r:r + 1], axis=0) <= r
        grown, n = ndimage.label(ndimage.binary_dilation(occ, structure=ball), structure=np.ones((3, 3, 3), bool))
        labels = np.where(occ, grown, 0)
    else:
        labels, n = ndimage.label(occ, structure=np.ones((3, 3, 3), bool))
    if n == 0:
        return [], []
    idx = np.arange(1, n + 1)
    counts = ndimage.sum_labels(np.ones_like(labels), labels, idx)
    slices = ndimage.find_objects(labels)
    vox_mm3 = (voxel * 1000.0) ** 3
    good: list[Proposal] = []
    small: list[Proposal] = []
    for lab, cnt, sl in zip(idx, counts, slices):
        if sl is None or cnt == 0:
            continue
        lo = origin + voxel * np.array([s.start for s in sl], float)
        hi = origin + voxel * np.array([s.stop - 1 for s in sl], float)
        lo_c = lo.copy()
        if sl[2].start == 0:  # touches the bottom: the part rests on the table
            lo_c[2] = table_z
        prop = Proposal(centre=0.5 * (lo_c + hi), extent=hi - lo_c + voxel, volume_mm3=float(cnt * vox_mm3),
                        source="density", label=int(lab))
        if seeds >= 2 and prop.volume_mm3 >= min_volume_mm3:
            cells = np.argwhere(labels[sl] == lab) + [s.start for s in sl]
            prop.seeds = cluster_seeds(origin + voxel * cells, seeds)
        (good if prop.volume_mm3 >= min_volume_mm3 else small).append(prop)
    good.sort(key=lambda p: -p.volume_mm3)
    return good, small


@runtime_checkable
class Segmenter(Protocol):
    """A 2D instance segmenter (e.g. Detic): one boolean mask per object instance."""

    def segment(self, image: np.ndarray) -> list[np.ndarray]:
        """(H, W, 3) uint8 RGB → list of (H, W) bool masks, one per instance. Blocks."""


class MaskFileSegmenter:
    """Instance masks from a label image (0 = background, i > 0 = instance i), e.g. truth/mask_XXXX.png."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    def segment(self, image: np.ndarray) -> list[np.ndarray]:
        import cv2

        lab = cv2.imread(str(self.path), cv2.IMREAD_UNCHANGED)
        if lab is None:
            raise FileNotFoundError(f"{self.path}: mask image not found or unreadable")
        if lab.ndim == 3:
            lab = lab[..., 0]
        if lab.shape[:2] != image.shape[:2]:
            raise ValueError(f"{self.path}: mask is {lab.shape[1]}×{lab.shape[0]}, the image "
                             f"{image.shape[1]}×{image.shape[0]}")
        return [lab == v for v in np.unique(lab) if v != 0]


def backproject(depth: np.ndarray, intrinsics: Intrinsics, base_T_cam: np.ndarray,
                mask: np.ndarray | None = None) -> np.ndarray:
    """(M, 3) base-frame points of the finite depths (z-depth, m) inside ``mask`` (undistorted)."""
    import cv2

    H, W = depth.shape
    sel = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        sel &= mask
    v, u = np.nonzero(sel)
    pix = np.stack([u, v], axis=1).astype(np.float64)[:, None, :]
    norm = cv2.undistortPoints(pix, intrinsics.K, np.asarray(intrinsics.dist, float)).reshape(-1, 2)
    z = depth[v, u]
    pc = np.concatenate([norm * z[:, None], z[:, None]], axis=1)
    return pc @ base_T_cam[:3, :3].T + base_T_cam[:3, 3]


def propose_from_view(depth: np.ndarray, masks: list[np.ndarray], intrinsics: Intrinsics,
                      base_T_cam: np.ndarray, min_pixels: int = 20) -> list[Proposal]:
    """The paper's proposals: per instance mask, the centre of mass of its depth points."""
    out = []
    for k, m in enumerate(masks):
        pts = backproject(depth, intrinsics, base_T_cam, m)
        if len(pts) < min_pixels:
            continue
        # the extent stays unknown (zeros): a view sees the top of a part only, so the fit bakes a
        # cube of the largest model around the centre and tries every model
        out.append(Proposal(centre=pts.mean(axis=0), source="view", label=k + 1, mask_pixels=int(m.sum())))
    return out


def render_depth(field_: object, base_T_cam: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """A depth map (H, W), z-depth in m (inf: no surface), rendered from the field for a camera.

    Uses the field's ``render(base_T_cam, intrinsics)`` (a dict with ``"depth"``, as
    :class:`fitngp.fitting.field.Field` returns) or ``render_depth(base_T_cam, intrinsics)``.
    """
    fn = getattr(field_, "render_depth", None)
    if callable(fn):
        d = fn(base_T_cam, intrinsics)
    else:
        fn = getattr(field_, "render", None)
        if not callable(fn):
            raise TypeError(f"{type(field_).__name__} cannot render depth (no render or render_depth method)")
        d = fn(base_T_cam, intrinsics)
        d = d["depth"] if isinstance(d, dict) else d
    if isinstance(d, torch.Tensor):
        d = d.detach().cpu().numpy()
    return np.asarray(d, dtype=np.float32)
