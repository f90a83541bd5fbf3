"""Posed-image datasets in the nerfstudio / instant-ngp ``transforms.json`` layout.

On disk::

    DATASET/
      transforms.json      camera model, intrinsics, one entry per frame
      images/frame_0000.png ...

``transform_matrix`` is camera-to-world with OpenGL camera axes (x right, y up, z backward), as
nerfstudio and instant-ngp expect; inside fitngp cameras are OpenCV-style (``base_T_cam``), and
the conversion happens only here. Poses are metric, in the robot base frame, never rescaled
(load in nerfstudio with ``--auto-scale-poses False --center-method none --orientation-method
none`` to keep them so). fitngp's extras live under ``"fitngp"`` keys, which other tools ignore:
per frame the joint state, the view index and the FK flange pose; per dataset the nominal
hand-eye used.

Writes are atomic and incremental (:class:`DatasetWriter`): the image first, then the whole
``transforms.json`` replaced, so a fault or Ctrl-C loses nothing already captured.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fitngp.camera import Intrinsics, cam_to_gl, gl_to_cam
from fitngp.io import atomic_write_json, read_image, read_json, write_image


class DatasetError(ValueError):
    """A dataset on disk is missing or malformed; the message names the file and the field."""


@dataclass
class DatasetFrame:
    """One posed image. ``base_T_cam``: 4×4, OpenCV camera axes, metres."""

    file_path: str
    base_T_cam: np.ndarray
    intrinsics: Intrinsics
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def view_index(self) -> int | None:
        v = self.extra.get("view_index")
        return None if v is None else int(v)


@dataclass
class Dataset:
    """A loaded dataset: the folder, its frames, and dataset-level extras."""

    root: Path
    frames: list[DatasetFrame]
    meta: dict[str, Any] = field(default_factory=dict)

    def image(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of frame ``i``."""
        return read_image(self.root / self.frames[i].file_path)

    def images(self) -> list[np.ndarray]:
        return [self.image(i) for i in range(len(self.frames))]

    def poses(self) -> np.ndarray:
        """(N, 4, 4) ``base_T_cam`` (OpenCV axes)."""
        return np.stack([f.base_T_cam for f in self.frames])

    def __len__(self) -> int:
        return len(self.frames)


_INTR_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h")


def _intrinsics_dict(K: Intrinsics) -> dict[str, Any]:
    d = list(K.dist) + [0.0] * (5 - len(K.dist))
    return {"fl_x": K.fx, "fl_y": K.fy, "cx": K.cx, "cy": K.cy, "w": K.width, "h": K.height,
            "k1": d[0], "k2": d[1], "p1": d[2], "p2": d[3], "k3": d[4]}


def _intrinsics_from(d: dict, base: dict, where: str) -> Intrinsics:
    merged = {**base, **{k: v for k, v in d.items() if k in (*_INTR_KEYS, "k1", "k2", "p1", "p2", "k3")}}
    missing = [k for k in _INTR_KEYS if k not in merged]
    if missing:
        raise DatasetError(f"{where}: missing intrinsics {', '.join(missing)} (need fl_x fl_y cx cy w h)")
    try:
        return Intrinsics(float(merged["fl_x"]), float(merged["fl_y"]), float(merged["cx"]), float(merged["cy"]),
                          int(merged["w"]), int(merged["h"]),
                          tuple(float(merged.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2", "k3")))
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{where}: intrinsics must be numbers ({e})") from None


def load_dataset(root: str | Path) -> Dataset:
    """Read ``root/transforms.json`` (written by fitngp or by nerfstudio / instant-ngp tools).

    Raises :class:`DatasetError` naming the file and the field when something is wrong.
    """
    root = Path(root)
    tf = root / "transforms.json" if root.is_dir() or not root.suffix else root
    if tf.suffix == ".json":
        root = tf.parent
    data = read_json(tf, DatasetError, "not found; a dataset is a folder with transforms.json and its images")
    if not isinstance(data, dict):
        raise DatasetError(f"{tf}: the top level must be an object with 'frames'")
    frames_raw = data.get("frames")
    if not isinstance(frames_raw, list) or not frames_raw:
        raise DatasetError(f"{tf}: 'frames' is missing or empty: the dataset has no images")
    base = {k: data[k] for k in (*_INTR_KEYS, "k1", "k2", "p1", "p2", "k3") if k in data}
    frames = []
    for i, fr in enumerate(frames_raw):
        where = f"{tf}: frames[{i}]"
        if not isinstance(fr, dict) or "file_path" not in fr or "transform_matrix" not in fr:
            raise DatasetError(f"{where}: needs 'file_path' and 'transform_matrix'")
        M = np.asarray(fr["transform_matrix"], dtype=float)
        if M.shape == (3, 4):
            M = np.vstack([M, [0, 0, 0, 1]])
        if M.shape != (4, 4) or not np.all(np.isfinite(M)):
            raise DatasetError(f"{where}.transform_matrix: expected a finite 4×4 matrix")
        sv = np.linalg.svd(M[:3, :3], compute_uv=False)
        if np.abs(sv - 1).max() > 1e-3 or np.linalg.det(M[:3, :3]) < 0:
            raise DatasetError(f"{where}.transform_matrix: its 3×3 part is not a rotation (singular values "
                               f"{', '.join(f'{v:.3g}' for v in sv)}); each frame needs a camera-to-world pose")
        fp = str(fr["file_path"])
        img = root / fp
        if not img.is_file():
            # instant-ngp datasets often omit the extension
            cands = sorted(img.parent.glob(img.name + ".*")) if img.parent.is_dir() else []
            if not cands:
                raise DatasetError(f"{where}.file_path: {img} does not exist")
            fp = str(cands[0].relative_to(root))
        frames.append(DatasetFrame(fp, gl_to_cam(M), _intrinsics_from(fr, base, where), dict(fr.get("fitngp", {}))))
    return Dataset(root, frames, dict(data.get("fitngp", {})))


class DatasetWriter:
    """Writes a dataset frame by frame, atomically; reopening an existing folder appends to it.

    Frames are kept in view-index order, so a resumed scan ends with the same file as an
    uninterrupted one.
    """

    def __init__(self, root: str | Path, intrinsics: Intrinsics, meta: dict[str, Any] | None = None,
                 image_ext: str = ".png"):
        self.root = Path(root)
        self.intrinsics = intrinsics
        self.meta = dict(meta or {})
        self.image_ext = image_ext
        self.frames: list[dict[str, Any]] = []
        tf = self.root / "transforms.json"
        if tf.is_file():
            existing = json.loads(tf.read_text(encoding="utf-8"))
            self.frames = list(existing.get("frames", []))
            self.meta = {**existing.get("fitngp", {}), **self.meta}

    def captured_views(self) -> set[int]:
        return {int(f["fitngp"]["view_index"]) for f in self.frames if "view_index" in f.get("fitngp", {})}

    def add(self, image: np.ndarray, base_T_cam: np.ndarray, view_index: int, extra: dict | None = None) -> str:
        """Write one frame's image, then the updated transforms.json. Returns the image's path."""
        rel = f"images/frame_{view_index:04d}{self.image_ext}"
        write_image(self.root / rel, image)
        entry = {"file_path": rel, "transform_matrix": cam_to_gl(np.asarray(base_T_cam, float)).tolist(),
                 "fitngp": {"view_index": int(view_index), **(extra or {})}}
        self.frames = [f for f in self.frames if f.get("fitngp", {}).get("view_index") != view_index]
        self.frames.append(entry)
        self.frames.sort(key=lambda f: f.get("fitngp", {}).get("view_index", 0))
        self.flush()
        return rel

    def flush(self) -> None:
        doc = {"camera_model": "OPENCV", **_intrinsics_dict(self.intrinsics),
               "fitngp": {"frame": "base", "units": "m", "camera_axes": "opengl", **self.meta},
               "frames": self.frames}
        atomic_write_json(self.root / "transforms.json", doc)
