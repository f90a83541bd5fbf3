"""Calibration pose planning: camera poses around the board with rotation diversity.

Each candidate is the reference view (the camera straight above the board centre, image up
along ``up_hint``) turned by angles about the camera's own x, y and z axes (±``max_angle_deg``
each), at a distance in ``distance_m``, aimed at a point near the board centre. Candidates that
do not see the whole board (with the nominal intrinsics) are dropped; the rest are picked by
farthest-point sampling in pose space so consecutive picks differ most, and near-duplicates
(within ``min_separation_mm`` AND ``min_separation_deg`` of a picked pose) are never picked.
Reachability and safety are the cell's business: pass ``feasible`` (e.g. IK + the scan's
safety checks); this module moves nothing.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from fitngp.calibration.board import board_size_m
from fitngp.calibration.config import BoardConfig
from fitngp.calibration.detect import CalibrationError
from fitngp.camera import Intrinsics
from fitngp.geometry import invert, look_at, make_T, rotation_angle_deg


@dataclass(frozen=True)
class PlannedPose:
    """A target pose: ``base_T_cam`` (OpenCV axes) and the flange pose ``base_T_tcp`` that puts
    the camera there through the nominal hand-eye. ``angles_deg``: turn about camera x, y, z
    from the reference view."""

    base_T_cam: np.ndarray
    base_T_tcp: np.ndarray
    angles_deg: tuple[float, float, float]
    distance_m: float


def board_outline(cfg: BoardConfig, base_T_board: np.ndarray) -> np.ndarray:
    """(4, 3) outer corners of the chequered area in the base frame."""
    w, h = board_size_m(cfg)
    pts = np.array([[0, 0, 0, 1], [w, 0, 0, 1], [w, h, 0, 1], [0, h, 0, 1]], float)
    return (base_T_board @ pts.T).T[:, :3]


def sees_board(base_T_cam: np.ndarray, outline: np.ndarray, intr: Intrinsics, margin_frac: float = 0.06,
               max_view_angle_deg: float = 50.0, board_normal: np.ndarray | None = None) -> bool:
    """Whether the whole board outline projects inside the image with a margin, and is not too oblique."""
    p = (invert(base_T_cam) @ np.column_stack([outline, np.ones(len(outline))]).T).T[:, :3]
    if np.any(p[:, 2] <= 0.05):
        return False
    u = intr.fx * p[:, 0] / p[:, 2] + intr.cx
    v = intr.fy * p[:, 1] / p[:, 2] + intr.cy
    mu, mv = margin_frac * intr.width, margin_frac * intr.height
    if u.min() < mu or u.max() > intr.width - 1 - mu or v.min() < mv or v.max() > intr.height - 1 - mv:
        return False
    if board_normal is not None:
        cos = float(np.dot(-base_T_cam[:3, 2], board_normal))
        if cos < np.cos(np.radians(max_view_angle_deg)):
            return False
    return True


def pose_distance(a: np.ndarray, b: np.ndarray, mm_per_deg: float = 4.0) -> float:
    """A pose-space distance: rotation degrees plus translation in units of ``mm_per_deg`` mm."""
    return rotation_angle_deg(a[:3, :3], b[:3, :3]) + np.linalg.norm(a[:3, 3] - b[:3, 3]) * 1000.0 / mm_per_deg


def is_near_duplicate(T: np.ndarray, others, min_mm: float, min_deg: float) -> bool:
    """True if ``T`` is within ``min_mm`` AND ``min_deg`` of any pose in ``others``."""
    for o in others:
        if (np.linalg.norm(T[:3, 3] - o[:3, 3]) * 1000.0 < min_mm
                and rotation_angle_deg(T[:3, :3], o[:3, :3]) < min_deg):
            return True
    return False


def reject_near_duplicates(poses, min_mm: float = 20.0, min_deg: float = 5.0) -> tuple[list[int], list[int]]:
    """Indices kept and indices rejected (near-duplicates of an earlier kept pose)."""
    kept: list[int] = []
    rejected: list[int] = []
    kept_T: list[np.ndarray] = []
    for i, T in enumerate(poses):
        if is_near_duplicate(T, kept_T, min_mm, min_deg):
            rejected.append(i)
        else:
            kept.append(i)
            kept_T.append(T)
    return kept, rejected


def plan_calibration_poses(board: BoardConfig, base_T_board: np.ndarray, tcp_T_cam: np.ndarray,
                           intr: Intrinsics, n_poses: int = 20, *, max_angle_deg: float = 25.0,
                           distance_m: tuple[float, float] = (0.30, 0.40), aim_jitter_m: float = 0.02,
                           up_hint: tuple[float, float, float] = (1.0, 0.0, 0.0),
                           min_separation_mm: float = 20.0, min_separation_deg: float = 5.0,
                           feasible: Callable[[PlannedPose], bool] | None = None,
                           candidates: int = 600, seed: int = 0) -> list[PlannedPose]:
    """``n_poses`` diverse camera poses that each see the whole board (see the module doc).

    ``base_T_board``: where the board lies (board frame, z into the board); ``tcp_T_cam``: the
    nominal hand-eye (to turn camera targets into flange targets); ``intr``: nominal intrinsics.
    Raises :class:`CalibrationError` when fewer than ``n_poses`` candidates survive (the board
    is out of reach, too large for the view, or the ranges too tight), saying what to change.
    """
    if n_poses < 3:
        raise CalibrationError(f"calibration.poses = {n_poses}: plan at least 3 poses (15–25 recommended)")
    rng = np.random.default_rng(seed)
    outline = board_outline(board, base_T_board)
    centre = outline.mean(axis=0)
    normal = -base_T_board[:3, 2]  # the printed face looks along −z of the board frame
    reference = look_at(centre + normal * np.mean(distance_m), centre, up_hint)
    cands: list[PlannedPose] = []
    # the reference view first, then the corners of the angle box, then random fill
    grid = [(0.0, 0.0, 0.0)]
    a = max_angle_deg
    grid += [(sx * a, sy * a, sz * a) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    grid += [tuple(rng.uniform(-a, a, 3)) for _ in range(candidates)]
    for k, ang in enumerate(grid):
        R = reference[:3, :3] @ Rotation.from_euler("xyz", ang, degrees=True).as_matrix()
        d = float(np.mean(distance_m)) if k == 0 else float(rng.uniform(*distance_m))
        aim = centre + (rng.uniform(-aim_jitter_m, aim_jitter_m, 3) * np.array([1, 1, 0]) if k else 0.0)
        base_T_cam = make_T(R, aim - R[:, 2] * d)
        if not sees_board(base_T_cam, outline, intr, board_normal=normal):
            continue
        angles = (float(ang[0]), float(ang[1]), float(ang[2]))
        cands.append(PlannedPose(base_T_cam, base_T_cam @ invert(tcp_T_cam), angles, d))
    chosen: list[PlannedPose] = []
    refused = 0
    remaining = list(cands)
    dist = np.full(len(remaining), np.inf)
    while remaining and len(chosen) < n_poses:
        i = int(np.argmax(dist)) if chosen else 0
        c = remaining.pop(i)
        dist = np.delete(dist, i)
        if is_near_duplicate(c.base_T_cam, [p.base_T_cam for p in chosen], min_separation_mm, min_separation_deg):
            continue
        if feasible is not None and not feasible(c):
            refused += 1
            continue
        chosen.append(c)
        dist = np.minimum(dist, [pose_distance(c.base_T_cam, r.base_T_cam) for r in remaining])
    if len(chosen) < n_poses:
        raise CalibrationError(
            f"only {len(chosen)} of {n_poses} calibration poses are usable ({len(cands)} candidates see the "
            f"whole board, {refused} refused as unreachable or unsafe): move the board closer to the arm "
            "(calibration.board_centre), widen calibration.distance_m, or plan fewer poses")
    return order_for_travel(chosen)


def order_for_travel(poses: list[PlannedPose]) -> list[PlannedPose]:
    """The same poses in nearest-neighbour order from the first (short arm moves between captures)."""
    if not poses:
        return []
    left = list(poses[1:])
    out = [poses[0]]
    while left:
        d = [pose_distance(out[-1].base_T_cam, p.base_T_cam) for p in left]
        out.append(left.pop(int(np.argmin(d))))
    return out
