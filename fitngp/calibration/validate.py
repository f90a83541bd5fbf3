"""Validation of a calibration: camera pose errors against a reference, and the quality report.

``camera_pose_errors`` answers "how far off are the camera poses a scan would compute from FK
and this hand-eye?" when the true camera poses are known (the simulated cell, or a motion
capture rig). ``format_report`` is the text the wizard prints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fitngp.calibration.detect import ViewResult
from fitngp.calibration.handeye import HandEyeResult
from fitngp.calibration.intrinsics import IntrinsicsResult
from fitngp.geometry import pose_error, to_xyz_quat


@dataclass(frozen=True)
class PoseErrorStats:
    """Camera pose errors over ``n`` views: mean / RMS / max, in mm and degrees."""

    n: int
    mean_mm: float
    rms_mm: float
    max_mm: float
    mean_deg: float
    rms_deg: float
    max_deg: float

    def line(self) -> str:
        return (f"{self.mean_mm:6.2f} mm mean, {self.max_mm:6.2f} mm max; "
                f"{self.mean_deg:6.3f}° mean, {self.max_deg:6.3f}° max  ({self.n} views)")


def pose_error_stats(est, true) -> PoseErrorStats:
    """Statistics of the errors between paired (N, 4, 4) poses."""
    e = np.array([pose_error(a, b) for a, b in zip(est, true)], float).reshape(-1, 2)
    if len(e) == 0:
        raise ValueError("pose_error_stats: no poses")
    mm, deg = e[:, 0], e[:, 1]
    return PoseErrorStats(len(e), float(mm.mean()), float(np.sqrt(np.mean(mm ** 2))), float(mm.max()),
                          float(deg.mean()), float(np.sqrt(np.mean(deg ** 2))), float(deg.max()))


def camera_pose_errors(base_T_tcp, tcp_T_cam: np.ndarray, true_base_T_cam) -> PoseErrorStats:
    """Errors of ``base_T_tcp[i] · tcp_T_cam`` (what the cell would believe) against the true camera poses."""
    T = np.asarray(base_T_tcp, float)
    return pose_error_stats(T @ tcp_T_cam, np.asarray(true_base_T_cam, float))


def _pose_text(T: np.ndarray) -> str:
    from scipy.spatial.transform import Rotation

    v = to_xyz_quat(T)
    rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True)
    return (f"t = [{v[0] * 1000:8.3f} {v[1] * 1000:8.3f} {v[2] * 1000:8.3f}] mm   "
            f"rpy = [{rpy[0]:8.3f} {rpy[1]:8.3f} {rpy[2]:8.3f}]°   "
            f"q_xyzw = [{v[3]:.6f} {v[4]:.6f} {v[5]:.6f} {v[6]:.6f}]")


def format_report(views: list[ViewResult], intrinsics: IntrinsicsResult | None, hand_eye: HandEyeResult | None,
                  truth: dict[str, str] | None = None) -> str:
    """The calibration quality report (plain text). ``truth``: extra lines (title → text) for the sim."""
    out = ["Calibration report", "=================="]
    usable = [v for v in views if v.ok]
    out.append(f"views: {len(views)} captured, {len(usable)} usable, {len(views) - len(usable)} rejected")
    for v in views:
        if not v.ok:
            out.append(f"  view {v.index:2d}: rejected — {v.reason}")
    if intrinsics is not None:
        k = intrinsics.intrinsics
        out.append("")
        out.append(f"intrinsics ({intrinsics.source}): fx {k.fx:.2f}  fy {k.fy:.2f}  cx {k.cx:.2f}  cy {k.cy:.2f} px"
                   f"  ({k.width}×{k.height})")
        out.append("  distortion k1 k2 p1 p2 k3: " + " ".join(f"{d:+.5f}" for d in k.dist[:5]))
        line = f"  reprojection RMS {intrinsics.rms_px:.3f} px"
        if np.isfinite(intrinsics.std_f_px[0]):
            line += f"; σ(fx) {intrinsics.std_f_px[0]:.2f} px ({intrinsics.std_f_px[0] / k.fx * 100:.3f} %)"
        out.append(line)
        if intrinsics.per_view_rms_px:
            worst = sorted(intrinsics.per_view_rms_px.items(), key=lambda kv: -kv[1])[:3]
            out.append("  worst views: " + ", ".join(f"{i} ({e:.3f} px)" for i, e in worst))
    if hand_eye is not None:
        h = hand_eye
        out.append("")
        out.append(f"hand-eye tcp_T_cam ({h.method}, {h.n_poses} poses):")
        out.append("  " + _pose_text(h.tcp_T_cam))
        out.append(f"  AX=XB residual RMS: {h.axxb_trans_mm:.3f} mm, {h.axxb_rot_deg:.4f}°")
        out.append(f"  board pose in base across views (RMS spread): {h.board_spread_mm:.3f} mm, "
                   f"{h.board_spread_deg:.4f}°")
        if np.isfinite(h.held_out_mm):
            out.append(f"  held-out views (5-fold), board pose predicted vs seen: {h.held_out_mm:.3f} mm, "
                       f"{h.held_out_deg:.4f}°")
        out.append(f"  rotation diversity: largest turn between poses {h.diversity.max_rotation_deg:.1f}°, "
                   f"rotation axes spread {h.diversity.axis_spread_deg:.1f}°")
        if h.agreement:
            out.append(f"  other methods vs {h.method}:")
            for m, (mm, deg) in h.agreement.items():
                note = ""
                if m == "refined" and np.isfinite(h.refined_rms_px):
                    note = f"   (corner reprojection RMS {h.refined_rms_px:.3f} px)"
                out.append(f"    {m:<11s} {mm:8.3f} mm  {deg:8.4f}°{note}")
    if truth:
        out.append("")
        out.append("against the simulated truth:")
        for title, text in truth.items():
            out.append(f"  {title}: {text}")
    return "\n".join(out)
