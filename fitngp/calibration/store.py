"""Saving and loading calibration results.

- The hand-eye as YAML: ``tcp_T_cam`` as translation + quaternion (x y z w) + rotation matrix,
  the method, the quality figures, the date and the camera serial (``camera.hand_eye_file``).
- The intrinsics in OpenCV's own YAML layout (``cv2.FileStorage``: ``camera_matrix``,
  ``distortion_coefficients``, ``image_width``, ``image_height``, ``avg_reprojection_error``),
  readable by any OpenCV program.

Both are written atomically.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from fitngp.camera import Intrinsics
from fitngp.errors import InputError
from fitngp.geometry import make_T, to_xyz_quat
from fitngp.io import atomic_write_text

HAND_EYE_FORMAT = "fitngp-hand-eye-1"


@dataclass
class HandEyeFile:
    """A saved hand-eye: ``tcp_T_cam`` (4×4, camera in OpenCV axes) and its provenance."""

    tcp_T_cam: np.ndarray
    method: str
    date: str
    camera_serial: str
    residuals: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


def _plain(o: Any) -> Any:
    """numpy → plain Python for yaml.safe_dump."""
    if isinstance(o, dict):
        return {str(k): _plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_plain(v) for v in o]
    if isinstance(o, np.ndarray):
        return _plain(o.tolist())
    if isinstance(o, (np.floating, float)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    return o


def pose_dict(T: np.ndarray) -> dict[str, Any]:
    v = to_xyz_quat(T)
    return {"translation_m": [float(x) for x in v[:3]], "quaternion_xyzw": [float(x) for x in v[3:]],
            "rotation_matrix": [[float(x) for x in row] for row in T[:3, :3]]}


def save_hand_eye(path: str | Path, tcp_T_cam: np.ndarray, method: str, residuals: dict[str, Any] | None = None,
                  camera_serial: str = "", date: str | None = None, extra: dict[str, Any] | None = None) -> Path:
    """Write the hand-eye YAML; returns the path."""
    path = Path(path)
    doc = {"format": HAND_EYE_FORMAT,
           "description": "eye-in-hand calibration: the camera's pose in the TCP (flange) frame, "
                          "camera axes OpenCV (x right, y down, z forward); base_T_cam = base_T_tcp · tcp_T_cam",
           "tcp_T_cam": pose_dict(np.asarray(tcp_T_cam, float)),
           "method": method,
           "date": date or _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
           "camera_serial": camera_serial,
           "residuals": _plain(residuals or {})}
    if extra:
        doc["extra"] = _plain(extra)
    atomic_write_text(path, yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120))
    return path


def _bad(path: Path, key: str, why: str) -> InputError:
    return InputError(f"{path}: {key}: {why}; re-run `fitngp calibrate` or fix the file")


def load_hand_eye(path: str | Path) -> HandEyeFile:
    """Read a hand-eye YAML written by :func:`save_hand_eye`; checks that quaternion and matrix agree."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such hand-eye file; run `fitngp calibrate` or set camera.hand_eye_file")
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as e:
        raise InputError(f"{path}: not valid YAML ({e})") from None
    if not isinstance(doc, dict) or "tcp_T_cam" not in doc:
        raise _bad(path, "tcp_T_cam", "missing")
    p = doc["tcp_T_cam"]
    try:
        t = np.asarray(p["translation_m"], float).reshape(3)
        q = np.asarray(p["quaternion_xyzw"], float).reshape(4)
        R = np.asarray(p["rotation_matrix"], float).reshape(3, 3)
    except (KeyError, TypeError, ValueError) as e:
        raise _bad(path, "tcp_T_cam", f"needs translation_m (3), quaternion_xyzw (4), rotation_matrix (3×3): {e}") \
            from None
    if abs(np.linalg.norm(q) - 1.0) > 1e-6:
        raise _bad(path, "tcp_T_cam.quaternion_xyzw", f"not a unit quaternion (norm {np.linalg.norm(q):.6f})")
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise _bad(path, "tcp_T_cam.rotation_matrix", "not a rotation matrix")
    from scipy.spatial.transform import Rotation

    if np.abs(Rotation.from_quat(q).as_matrix() - R).max() > 1e-6:
        raise _bad(path, "tcp_T_cam", "quaternion and rotation matrix disagree")
    return HandEyeFile(make_T(R, t), str(doc.get("method", "")), str(doc.get("date", "")),
                       str(doc.get("camera_serial", "")), dict(doc.get("residuals") or {}),
                       dict(doc.get("extra") or {}))


def save_intrinsics(path: str | Path, intr: Intrinsics, rms_px: float | None = None, camera_serial: str = "",
                    n_views: int | None = None) -> Path:
    """Write intrinsics in OpenCV's YAML layout (``cv2.FileStorage``)."""
    import cv2

    path = Path(path)
    fs = cv2.FileStorage(path.name, cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY | cv2.FILE_STORAGE_FORMAT_YAML)
    fs.write("calibration_time", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
    if n_views is not None:
        fs.write("nr_of_frames", int(n_views))
    fs.write("image_width", int(intr.width))
    fs.write("image_height", int(intr.height))
    fs.write("camera_matrix", intr.K)
    fs.write("distortion_coefficients", np.asarray(intr.dist, float).reshape(-1, 1))
    if rms_px is not None:
        fs.write("avg_reprojection_error", float(rms_px))
    fs.write("camera_serial", camera_serial)
    atomic_write_text(path, fs.releaseAndGetString())
    return path


def load_intrinsics(path: str | Path) -> Intrinsics:
    """Read intrinsics from an OpenCV YAML file (``camera_matrix``, ``distortion_coefficients``,
    ``image_width``, ``image_height``)."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such intrinsics file")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise InputError(f"{path}: OpenCV cannot read this file as YAML/XML")
        K = fs.getNode("camera_matrix").mat()
        d = fs.getNode("distortion_coefficients").mat()
        w = fs.getNode("image_width").real()
        h = fs.getNode("image_height").real()
    finally:
        fs.release()
    if K is None or K.shape != (3, 3):
        raise InputError(f"{path}: camera_matrix: missing or not 3×3")
    if not w or not h:
        raise InputError(f"{path}: image_width / image_height: missing")
    dist = tuple(float(x) for x in (np.zeros(5) if d is None else d.reshape(-1)))
    if len(dist) < 5:
        dist = dist + (0.0,) * (5 - len(dist))
    return Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(w), int(h), dist)
