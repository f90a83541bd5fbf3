"""The field's training rays: box_rays keeps exactly the pixels whose ray ends on the table
inside the box's footprint, whatever the camera (distortion, a footprint corner behind it)."""

from __future__ import annotations

import numpy as np
import torch

from fitngp.camera import Intrinsics
from fitngp.dataset import Dataset, DatasetFrame
from fitngp.fitting.field.data import box_rays, camera_dirs, intrinsics_at
from fitngp.geometry import look_at
from fitngp.io import write_image


def _reference(dataset: Dataset, poses, lo, hi, factor: int, margin: float) -> list[tuple[int, int]]:
    """(frame, pixel) of every ray that goes down and meets the plane inside the footprint,
    tested on every pixel."""
    out = []
    for i, f in enumerate(dataset.frames):
        dc = camera_dirs(intrinsics_at(f.intrinsics, factor)).astype(np.float64)
        d = dc @ poses[i][:3, :3].T
        o = poses[i][:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            tp = (lo[2] - o[2]) / d[:, 2]
        hx, hy = o[0] + tp * d[:, 0], o[1] + tp * d[:, 1]
        keep = ((d[:, 2] < -1e-6) & (hx >= lo[0] + margin) & (hx <= hi[0] - margin)
                & (hy >= lo[1] + margin) & (hy <= hi[1] - margin))
        out += [(i, int(p)) for p in np.nonzero(keep)[0]]
    return out


def _dataset(tmp_path) -> Dataset:
    rng = np.random.default_rng(3)
    plain = Intrinsics(300.0, 300.0, 79.5, 59.5, 160, 120)
    warped = Intrinsics(310.0, 305.0, 81.0, 58.0, 160, 120, (-0.25, 0.08, 0.001, -0.002, 0.0))
    target = np.array([0.45, 0.0, 0.0])
    cams = [
        (look_at(np.array([0.45, 0.0, 0.35]), target, (1.0, 0.0, 0.0)), plain),      # straight down
        (look_at(np.array([0.20, -0.10, 0.25]), target), warped),                      # oblique, distorted
        # nearly level: the footprint's far corners are behind the camera's image plane or near it
        (look_at(np.array([0.30, 0.25, 0.012]), np.array([0.50, -0.05, 0.0])), plain),
        (look_at(np.array([0.45, 0.05, -0.05]), target), plain),                       # under the table
    ]
    frames = []
    for k, (T, K) in enumerate(cams):
        rel = f"images/frame_{k:04d}.png"
        write_image(tmp_path / rel, rng.integers(0, 256, (K.height, K.width, 3), dtype=np.uint8))
        frames.append(DatasetFrame(rel, T, K))
    return Dataset(tmp_path, frames)


def test_box_rays_keeps_exactly_the_pixels_that_end_in_the_footprint(tmp_path):
    ds = _dataset(tmp_path)
    poses = ds.poses()
    boxes = [((0.30, -0.15, 0.0), (0.60, 0.15, 0.08)),     # the global box
             ((0.43, -0.02, 0.0), (0.47, 0.03, 0.02)),     # a local field's box
             ((0.449, 0.0, 0.0), (0.451, 0.002, 0.01))]    # a few pixels wide
    images: dict = {}
    for lo, hi in boxes:
        for factor, margin in ((1, 0.0), (2, 0.0), (1, 0.004)):
            if margin and hi[0] - lo[0] < 3 * margin:
                continue
            lo_a, hi_a = np.array(lo), np.array(hi)
            want = _reference(ds, poses, lo_a, hi_a, factor, margin)
            if not want:
                continue
            rays = box_rays(ds, list(range(len(ds))), poses, lo_a, hi_a, factor, torch.device("cpu"),
                            margin=margin, images=images)
            got = list(zip(rays.frame.tolist(), rays.pixel.tolist()))
            assert got == want, (lo, hi, factor, margin)
            # each ray carries its own pixel's colour and direction
            for fr in set(rays.frame.tolist()):
                sel = rays.frame == fr
                K = intrinsics_at(ds.frames[fr].intrinsics, factor)
                img = ds.image(fr) if factor == 1 else None
                if img is not None:
                    assert np.array_equal(rays.rgb[sel].numpy(), img.reshape(-1, 3)[rays.pixel[sel].numpy()])
                assert np.array_equal(rays.dirs_cam[sel].numpy(), camera_dirs(K)[rays.pixel[sel].numpy()])
    # the nearly level camera (whose footprint does not lie wholly in front of it) sees the global box
    rays = box_rays(ds, [2], poses, np.array(boxes[0][0]), np.array(boxes[0][1]), 1, torch.device("cpu"))
    assert len(rays) > 100
