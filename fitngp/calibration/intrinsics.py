"""Camera intrinsics from ChArUco views (``cv2.calibrateCameraExtended``) or from the factory.

The distortion vector is OpenCV's ``[k1, k2, p1, p2, k3]``; which terms are free is
``distortion_model``: "k1k2" (default: radial only), "k1k2p1p2", "k1k2p1p2k3" or "none".
Tangential terms trade off against the principal point: measured on 20 synthetic views of the
default board, freeing p1, p2 moved cx, cy by 0.3–0.4 px (0.04° of hand-eye rotation) while the
radial-only model held them within 0.1 px. Free them only for a lens that needs it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fitngp.calibration.detect import CalibrationError, ViewResult, solve_view_pose
from fitngp.camera import Intrinsics
from fitngp.geometry import make_T


@dataclass
class IntrinsicsResult:
    """Intrinsics with their evidence.

    ``source``: "calibrated" or "factory". ``rms_px``: overall reprojection RMS;
    ``per_view_rms_px``: view index → RMS; ``std_f_px``: 1-σ uncertainty of fx, fy (calibrated only);
    ``cam_T_board``: view index → board pose found with these intrinsics.
    """

    intrinsics: Intrinsics
    source: str
    rms_px: float
    per_view_rms_px: dict[int, float] = field(default_factory=dict)
    std_f_px: tuple[float, float] = (float("nan"), float("nan"))
    cam_T_board: dict[int, np.ndarray] = field(default_factory=dict)

    def summary(self) -> dict:
        k = self.intrinsics
        worst = max(self.per_view_rms_px.items(), key=lambda kv: kv[1]) if self.per_view_rms_px else (None, 0.0)
        return {"source": self.source, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "dist": list(k.dist),
                "width": k.width, "height": k.height, "rms_px": self.rms_px, "views": len(self.per_view_rms_px),
                "worst_view": worst[0], "worst_view_rms_px": worst[1],
                "std_fx_px": self.std_f_px[0], "std_fy_px": self.std_f_px[1]}


DISTORTION_MODELS = ("none", "k1k2", "k1k2p1p2", "k1k2p1p2k3")


def _flags(distortion_model: str) -> int:
    import cv2

    fixed = {"none": cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
             "k1k2": cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
             "k1k2p1p2": cv2.CALIB_FIX_K3,
             "k1k2p1p2k3": 0}
    if distortion_model not in fixed:
        raise CalibrationError(f"distortion model {distortion_model!r}: use one of {', '.join(DISTORTION_MODELS)}")
    return fixed[distortion_model]


def calibrate_intrinsics(views: list[ViewResult], image_size: tuple[int, int], guess: Intrinsics | None = None,
                         distortion_model: str = "k1k2", min_views: int = 5,
                         max_rel_std_f: float = 0.005) -> IntrinsicsResult:
    """Calibrate from the usable ``views`` (their detections); ``image_size`` = (width, height).

    ``guess`` (e.g. the factory or nominal intrinsics) seeds the solver. Refuses with
    :class:`CalibrationError` when fewer than ``min_views`` usable views exist or when the focal
    length is poorly determined (σ_f / f > ``max_rel_std_f``: the board was seen from too few
    angles; tilt it by 20–30° in several directions).
    """
    import cv2

    usable = [v for v in views if v.ok and v.detection is not None]
    if len(usable) < min_views:
        raise CalibrationError(
            f"only {len(usable)} usable board view(s) for intrinsics (need {min_views}): capture more "
            "views with the whole board in the image, or use the camera's factory intrinsics")
    w, h = image_size
    dets = [v.detection for v in usable if v.detection is not None]  # all of them (usable's filter)
    obj = [d.object_points.astype(np.float32).reshape(-1, 1, 3) for d in dets]
    img = [d.corners.astype(np.float32).reshape(-1, 1, 2) for d in dets]
    flags = _flags(distortion_model)
    if guess is not None:
        K0 = guess.K.copy()
        d0 = np.zeros(5)
        d0[:min(5, len(guess.dist))] = np.asarray(guess.dist, float).reshape(-1)[:5]
        free = {"none": 0, "k1k2": 2, "k1k2p1p2": 4, "k1k2p1p2k3": 5}[distortion_model]
        d0[free:] = 0.0  # held terms stay where they start: at zero
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
    else:
        f0 = float(max(w, h))
        K0 = np.array([[f0, 0, (w - 1) / 2], [0, f0, (h - 1) / 2], [0, 0, 1]])
        d0 = np.zeros(5)
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rms, K, dist, rvecs, tvecs, std_intr, _std_ext, per_view = cv2.calibrateCameraExtended(
        obj, img, (w, h), K0, d0.copy(), flags=flags, criteria=criteria)
    K = np.asarray(K, float)
    dist = np.asarray(dist, float).reshape(-1)[:5]
    std = np.asarray(std_intr, float).reshape(-1)
    intr = Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(w), int(h),
                      tuple(float(x) for x in dist))
    rel = max(std[0] / intr.fx, std[1] / intr.fy)
    if not np.isfinite(rel) or rel > max_rel_std_f:
        raise CalibrationError(
            f"focal length poorly determined (σ = {std[0]:.1f} px on fx = {intr.fx:.1f} px, {rel * 100:.2f} % > "
            f"{max_rel_std_f * 100:.2f} %): the views are too similar; tilt the camera 20–30° about different "
            "axes and fill more of the image with the board")
    per = {v.index: float(e) for v, e in zip(usable, np.asarray(per_view).reshape(-1))}
    poses = {v.index: make_T(cv2.Rodrigues(r)[0], t.reshape(3)) for v, r, t in zip(usable, rvecs, tvecs)}
    return IntrinsicsResult(intr, "calibrated", float(rms), per, (float(std[0]), float(std[1])), poses)


def factory_intrinsics(views: list[ViewResult], intr: Intrinsics) -> IntrinsicsResult:
    """Use the camera's own intrinsics (e.g. the OAK's EEPROM); per-view RMS from PnP under them."""
    per, poses = {}, {}
    for v in views:
        if v.ok and v.detection is not None:
            T, rms = solve_view_pose(v.detection, intr)
            per[v.index] = rms
            poses[v.index] = T
    total = float(np.sqrt(np.mean(np.square(list(per.values()))))) if per else float("nan")
    return IntrinsicsResult(intr, "factory", total, per, cam_T_board=poses)


def intrinsics_error(est: Intrinsics, true: Intrinsics) -> dict[str, float]:
    """Relative focal errors (fraction) and principal-point errors (px) of ``est`` against ``true``."""
    return {"fx_rel": abs(est.fx - true.fx) / true.fx, "fy_rel": abs(est.fy - true.fy) / true.fy,
            "cx_px": abs(est.cx - true.cx), "cy_px": abs(est.cy - true.cy)}
