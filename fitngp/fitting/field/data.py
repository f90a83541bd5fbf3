"""Training rays from a posed-image dataset: pixels whose rays end on the table inside a box."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from fitngp.camera import Intrinsics
from fitngp.dataset import Dataset, DatasetError


def pixel_dirs(K: Intrinsics, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N, 3) float64 unit ray directions in the camera frame (OpenCV axes) through the pixel
    coordinates ``u``, ``v`` (any shape, pixel centres at integers), undistorted when the camera
    has distortion."""
    pix = np.stack([np.ravel(u), np.ravel(v)], 1).astype(np.float64)
    if any(abs(c) > 0 for c in K.dist):
        import cv2

        und = cv2.undistortPoints(pix[:, None, :], K.K, np.asarray(K.dist, float))[:, 0, :]
        x, y = und[:, 0], und[:, 1]
    else:
        x = (pix[:, 0] - K.cx) / K.fx
        y = (pix[:, 1] - K.cy) / K.fy
    d = np.stack([x, y, np.ones_like(x)], 1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def camera_dirs(K: Intrinsics) -> np.ndarray:
    """(H·W, 3) float32 unit ray directions of every pixel (:func:`pixel_dirs`), row by row."""
    u, v = np.meshgrid(np.arange(K.width, dtype=np.float64), np.arange(K.height, dtype=np.float64))
    return pixel_dirs(K, u, v).astype(np.float32)


def downscale_image(img: np.ndarray, factor: int) -> np.ndarray:
    """Area-average downscale of an (H, W, 3) uint8 image by an integer factor."""
    if factor == 1:
        return img
    import cv2

    h, w = img.shape[0] // factor, img.shape[1] // factor
    return cv2.resize(img[:h * factor, :w * factor], (w, h), interpolation=cv2.INTER_AREA)


@dataclass
class RayTable:
    """Rays of many frames: ``frame`` (R,) long index into the pose list, ``dirs_cam`` (R, 3),
    ``rgb`` (R, 3) uint8, and ``pixel`` (R,) flat pixel index in its (scaled) image."""

    frame: torch.Tensor
    dirs_cam: torch.Tensor
    rgb: torch.Tensor
    pixel: torch.Tensor
    texture: torch.Tensor | None = None
    """(R,) float32 image gradient magnitude at each ray's pixel (grey levels per pixel): where a
    camera pose can be read from the image (edges, print), for the pose alignment rounds."""

    def __len__(self) -> int:
        return int(self.frame.shape[0])


def intrinsics_at(K: Intrinsics, factor: int) -> Intrinsics:
    return K if factor == 1 else K.scaled(K.width // factor, K.height // factor)


def box_rays(dataset: Dataset, frames: list[int], poses: np.ndarray, box_min: np.ndarray, box_max: np.ndarray,
             factor: int, device: torch.device, margin: float = 0.0, images: dict | None = None) -> RayTable:
    """All pixels of ``frames`` (at 1/``factor`` resolution) whose ray under ``poses[i]``
    enters the box and reaches the table plane (``box_min[2]``) inside its footprint shrunk by
    ``margin`` — so every ray ends inside the box and no background model is needed.

    ``images``: a cache shared between calls, keyed ``(frame, factor)`` for the decoded images and
    ``("texture", frame, factor)`` for their gradient magnitude."""
    fr_l, dirs_l, rgb_l, pix_l, tex_l = [], [], [], [], []
    cache: dict[Intrinsics, tuple[np.ndarray, np.ndarray]] = {}
    lo = np.asarray(box_min, float)
    hi = np.asarray(box_max, float)
    foot = np.array([[lo[0] + margin, lo[1] + margin], [hi[0] - margin, lo[1] + margin],
                     [hi[0] - margin, hi[1] - margin], [lo[0] + margin, hi[1] - margin]])
    for i in frames:
        f = dataset.frames[i]
        K = intrinsics_at(f.intrinsics, factor)
        if K not in cache:
            dc0 = camera_dirs(K)
            cache[K] = (dc0, dc0[:, :2].astype(np.float64) / dc0[:, 2:].astype(np.float64))
        dc, xy_n = cache[K]
        T = poses[i]
        o = T[:3, 3]
        R = T[:3, :3]
        cand = _footprint_pixels(xy_n, R, o, foot, lo[2])
        # the exact test on the candidates only, a column at a time (the (H·W, 3) float64
        # product and the reductions over its short axis were most of a local field's set-up)
        dcc = dc if cand is None else dc[cand]
        dz = dcc @ R[2]
        down = np.nonzero(dz < -1e-6)[0]
        dd = dcc[down]
        tp = (lo[2] - o[2]) / dz[down]
        hx = o[0] + tp * (dd @ R[0])
        hy = o[1] + tp * (dd @ R[1])
        inside = (hx >= lo[0] + margin) & (hx <= hi[0] - margin) & (hy >= lo[1] + margin) & (hy <= hi[1] - margin)
        idx = down[inside] if cand is None else cand[down[inside]]
        # the ray must come from above the box top or through its sides before the plane: a ray
        # whose plane hit is in the footprint necessarily crosses the box, so this suffices
        if not idx.size:
            continue
        key = (i, factor)
        if images is not None and key in images:
            img = images[key]
        else:
            try:
                img = downscale_image(dataset.image(i), factor)
            except (FileNotFoundError, ValueError) as e:
                raise DatasetError(str(e)) from None
            if img.shape[0] != K.height or img.shape[1] != K.width:
                raise DatasetError(f"{dataset.root / f.file_path}: image is {img.shape[1]}×{img.shape[0]}, "
                                   f"intrinsics say {K.width}×{K.height}")
            if images is not None:
                images[key] = img
        fr_l.append(np.full(idx.size, i, np.int64))
        dirs_l.append(dc[idx])
        rgb_l.append(img.reshape(-1, 3)[idx])
        pix_l.append(idx)
        tex_key = ("texture", i, factor)
        if images is not None and tex_key in images:
            tex = images[tex_key]
        else:
            tex = texture_magnitude(img).reshape(-1)
            if images is not None:
                images[tex_key] = tex
        tex_l.append(tex[idx])
    if not fr_l:
        raise DatasetError(f"{dataset.root}: no pixel of the training views sees the table inside the field's box "
                           f"{np.round(lo, 3).tolist()} – {np.round(hi, 3).tolist()}; check the box or the poses")
    return RayTable(torch.from_numpy(np.concatenate(fr_l)).to(device),
                    torch.from_numpy(np.concatenate(dirs_l)).to(device),
                    torch.from_numpy(np.concatenate(rgb_l)).to(device),
                    torch.from_numpy(np.concatenate(pix_l)).to(device),
                    torch.from_numpy(np.concatenate(tex_l)).to(device))


def _footprint_pixels(xy_n: np.ndarray, R: np.ndarray, o: np.ndarray, foot: np.ndarray, z: float
                      ) -> np.ndarray | None:
    """The pixels (indices into ``xy_n``, the pixels' undistorted normalised coordinates) whose
    normalised coordinates lie in the bounding box of the footprint ``foot`` (4, 2) on the plane
    at height ``z`` as the camera (``R``, ``o``: camera to base) sees it: a superset of the pixels
    whose ray ends in the footprint (the plane's image of a convex polygon wholly in front of the
    camera is the convex hull of its corners' images). None when that does not hold (the camera
    at or under the plane, a corner behind it): then every pixel is a candidate."""
    if o[2] <= z:
        return None
    P = np.column_stack([foot, np.full(len(foot), z)]) - o
    pc = P @ R  # camera-frame corners (R's columns are the camera axes in the base frame)
    if np.any(pc[:, 2] <= 1e-9):
        return None
    uv = pc[:, :2] / pc[:, 2:]
    pad = 1e-6  # in normalised units (~1e-3 px): the exact test that follows decides
    a, b = uv.min(0) - pad, uv.max(0) + pad
    return np.nonzero((xy_n[:, 0] >= a[0]) & (xy_n[:, 0] <= b[0]) & (xy_n[:, 1] >= a[1]) & (xy_n[:, 1] <= b[1]))[0]


def texture_magnitude(img: np.ndarray) -> np.ndarray:
    """(H, W) float32 gradient magnitude of the grey image (Sobel, grey levels per pixel)."""
    import cv2

    g = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY).astype(np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    return np.sqrt(gx * gx + gy * gy)


def scan_centre(poses: np.ndarray, table_z: float) -> np.ndarray:
    """The point the cameras look at: least-squares intersection of the optical axes, dropped
    onto the table plane (falls back to the mean of the axes' table hits)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for T in poses:
        c, z = T[:3, 3], T[:3, 2]
        P = np.eye(3) - np.outer(z, z)
        A += P
        b += P @ c
    try:
        p = np.linalg.solve(A, b)
    except np.linalg.LinAlgError:
        hits = [T[:3, 3] + (table_z - T[2, 3]) / T[2, 2] * T[:3, 2] for T in poses if T[2, 2] < -1e-3]
        p = np.mean(hits, 0) if hits else poses[:, :3, 3].mean(0)
    p = np.asarray(p, float)
    p[2] = table_z
    return p
