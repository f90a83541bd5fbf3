"""Eye-in-hand calibration: ``tcp_T_cam`` from arm poses and board poses (``cv2.calibrateHandEye``).

Inputs per usable view i: ``base_T_tcp[i]`` (the arm's reported flange pose) and
``cam_T_board[i]`` (PnP). The board is fixed, so ``base_T_tcp[i] · X · cam_T_board[i]`` is the
same for every i; X = ``tcp_T_cam``. For each pair (i, j): A = base_T_tcp[j]⁻¹ · base_T_tcp[i],
B = cam_T_board[j] · cam_T_board[i]⁻¹, and A·X = X·B.

The method is passed to OpenCV BY KEYWORD: positionally it lands in an output slot and every
call silently runs Tsai (opencv #27625).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from fitngp.calibration.detect import CalibrationError
from fitngp.geometry import invert, make_T, pose_error

METHOD_NAMES = ("tsai", "park", "horaud", "andreff", "daniilidis")


def method_flag(name: str) -> int:
    """The ``cv2.CALIB_HAND_EYE_*`` constant for a method name."""
    import cv2

    flags = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK,
             "horaud": cv2.CALIB_HAND_EYE_HORAUD, "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
             "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}
    if name not in flags:
        raise CalibrationError(f"unknown hand-eye method {name!r}; use one of {', '.join(METHOD_NAMES)}")
    return flags[name]


def _stack(poses, what: str) -> np.ndarray:
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise CalibrationError(f"{what}: expected a list of 4×4 poses, got shape {arr.shape}")
    return arr


# ---------------------------------------------------------------------------------------------
# degeneracy


@dataclass(frozen=True)
class MotionDiversity:
    """How well the tool's rotations condition the hand-eye problem.

    ``max_rotation_deg``: the largest rotation between any two poses; ``axis_spread_deg``: the
    largest angle between a relative rotation axis (of pairs rotating ≥ ``min_rotation_deg``)
    and their principal axis — 0 when all rotations are about parallel axes.
    """

    n_poses: int
    max_rotation_deg: float
    axis_spread_deg: float
    n_rotating_pairs: int


def motion_diversity(base_T_tcp, min_rotation_deg: float = 3.0) -> MotionDiversity:
    T = _stack(base_T_tcp, "base_T_tcp")
    R = T[:, :3, :3]
    n = len(T)
    axes, max_angle = [], 0.0
    for i in range(n):
        for j in range(i + 1, n):
            rv = Rotation.from_matrix(R[i].T @ R[j]).as_rotvec()
            ang = float(np.degrees(np.linalg.norm(rv)))
            max_angle = max(max_angle, ang)
            if ang >= min_rotation_deg:
                # the axis in the base frame, so axes of different pairs are comparable
                axes.append(R[i] @ (rv / np.linalg.norm(rv)))
    spread = 0.0
    if len(axes) >= 2:
        a = np.asarray(axes)
        w, v = np.linalg.eigh(a.T @ a)
        principal = v[:, -1]
        cosines = np.clip(np.abs(a @ principal), 0.0, 1.0)
        spread = float(np.degrees(np.arccos(cosines.min())))
    return MotionDiversity(n, max_angle, spread, len(axes))


def check_motion(base_T_tcp, min_poses: int = 3, min_rotation_deg: float = 3.0,
                 min_axis_spread_deg: float = 5.0) -> MotionDiversity:
    """Refuse (CalibrationError) data that cannot determine the hand-eye; return its diversity."""
    T = _stack(base_T_tcp, "base_T_tcp")
    if len(T) < min_poses:
        raise CalibrationError(
            f"only {len(T)} usable pose(s): the hand-eye needs at least {min_poses} (two motions with "
            "different rotation axes); plan 15–25 poses and keep the board in view in each")
    d = motion_diversity(T, min_rotation_deg)
    if d.n_rotating_pairs == 0:
        raise CalibrationError(
            f"the tool never rotates (largest rotation between poses {d.max_rotation_deg:.2f}° < "
            f"{min_rotation_deg}°: pure translations): the hand-eye rotation is unobservable; tilt the "
            "camera by ±15–25° about different axes between poses")
    if d.axis_spread_deg < min_axis_spread_deg:
        raise CalibrationError(
            f"all rotations between poses are about parallel axes (spread {d.axis_spread_deg:.2f}° < "
            f"{min_axis_spread_deg}°): the translation along that axis is unobservable; add tilts about "
            "at least two different axes (e.g. roll and pitch of the camera as well as yaw)")
    return d


# ---------------------------------------------------------------------------------------------
# solving


def solve(base_T_tcp, cam_T_board, method: str = "tsai") -> np.ndarray:
    """``tcp_T_cam`` by one OpenCV method (no checks; see :func:`calibrate_hand_eye`)."""
    import cv2

    T = _stack(base_T_tcp, "base_T_tcp")
    C = _stack(cam_T_board, "cam_T_board")
    if len(T) != len(C):
        raise CalibrationError(f"{len(T)} arm poses but {len(C)} board poses: they must pair up")
    R_c2g, t_c2g = cv2.calibrateHandEye(
        R_gripper2base=[r for r in T[:, :3, :3]], t_gripper2base=[t.reshape(3, 1) for t in T[:, :3, 3]],
        R_target2cam=[r for r in C[:, :3, :3]], t_target2cam=[t.reshape(3, 1) for t in C[:, :3, 3]],
        method=method_flag(method))  # by keyword: opencv #27625
    X = make_T(np.asarray(R_c2g, float), np.asarray(t_c2g, float).reshape(3))
    if not np.all(np.isfinite(X)):
        raise CalibrationError(f"hand-eye method {method} returned a non-finite result")
    return X


def board_in_base(base_T_tcp, tcp_T_cam: np.ndarray, cam_T_board) -> np.ndarray:
    """(N, 4, 4) the board's pose in the base implied by each view."""
    T = _stack(base_T_tcp, "base_T_tcp")
    C = _stack(cam_T_board, "cam_T_board")
    return T @ tcp_T_cam @ C


def mean_pose(poses: np.ndarray) -> np.ndarray:
    """Chordal mean rotation and mean translation of (N, 4, 4) poses."""
    R = Rotation.from_matrix(poses[:, :3, :3]).mean().as_matrix()
    return make_T(R, poses[:, :3, 3].mean(axis=0))


def spread(poses: np.ndarray) -> tuple[float, float]:
    """(RMS translation mm, RMS rotation deg) of poses about their mean."""
    m = mean_pose(poses)
    e = np.array([pose_error(p, m) for p in poses])
    return float(np.sqrt(np.mean(e[:, 0] ** 2))), float(np.sqrt(np.mean(e[:, 1] ** 2)))


def axxb_residuals(base_T_tcp, tcp_T_cam: np.ndarray, cam_T_board) -> tuple[np.ndarray, np.ndarray]:
    """Per pair (i < j): (rotation deg, translation mm) of A·X versus X·B."""
    T = _stack(base_T_tcp, "base_T_tcp")
    C = _stack(cam_T_board, "cam_T_board")
    X = tcp_T_cam
    rot, trans = [], []
    for i in range(len(T)):
        for j in range(i + 1, len(T)):
            A = invert(T[j]) @ T[i]
            B = C[j] @ invert(C[i])
            mm, deg = pose_error(A @ X, X @ B)
            rot.append(deg)
            trans.append(mm)
    return np.asarray(rot), np.asarray(trans)


@dataclass
class HandEyeResult:
    """A solved hand-eye with the evidence for trusting it (mm and degrees where a person reads them).

    ``tcp_T_cam``: the chosen method's result. ``methods`` may hold "refined" (see
    :func:`refine_hand_eye`), reported and never gating. ``axxb_rot_deg``/``axxb_trans_mm``: RMS A·X vs X·B
    over all pose pairs. ``board_spread_mm``/``_deg``: RMS scatter of the board's pose in the base
    across views (0 for perfect data). ``agreement``: each other method's difference from the chosen
    one, (mm, deg). ``held_out_mm``/``_deg``: RMS error predicting held-out views' board pose
    (k-fold). ``base_T_board``: the board's mean pose in the base.
    """

    tcp_T_cam: np.ndarray
    method: str
    n_poses: int
    axxb_rot_deg: float
    axxb_trans_mm: float
    board_spread_mm: float
    board_spread_deg: float
    base_T_board: np.ndarray
    diversity: MotionDiversity
    methods: dict[str, np.ndarray] = field(default_factory=dict)
    agreement: dict[str, tuple[float, float]] = field(default_factory=dict)
    held_out_mm: float = float("nan")
    held_out_deg: float = float("nan")
    view_indices: list[int] = field(default_factory=list)
    refined_rms_px: float = float("nan")
    """Corner reprojection RMS of the refined hand-eye (``methods["refined"]``), when computed."""

    def summary(self) -> dict:
        """Plain numbers for the report and the saved file."""
        return {"method": self.method, "poses": self.n_poses,
                "axxb_rotation_deg": self.axxb_rot_deg, "axxb_translation_mm": self.axxb_trans_mm,
                "board_spread_mm": self.board_spread_mm, "board_spread_deg": self.board_spread_deg,
                "held_out_mm": self.held_out_mm, "held_out_deg": self.held_out_deg,
                "refined_reprojection_rms_px": self.refined_rms_px,
                "max_rotation_between_poses_deg": self.diversity.max_rotation_deg,
                "rotation_axis_spread_deg": self.diversity.axis_spread_deg,
                "agreement": {k: {"mm": v[0], "deg": v[1]} for k, v in self.agreement.items()}}


def with_hand_eye(result: HandEyeResult, base_T_tcp, cam_T_board, tcp_T_cam: np.ndarray, method: str,
                  folds: int = 5) -> HandEyeResult:
    """``result`` with its hand-eye replaced by ``tcp_T_cam`` (named ``method``) and every figure
    recomputed for it; the comparison keeps all methods, now measured against the new one."""
    T = _stack(base_T_tcp, "base_T_tcp")
    C = _stack(cam_T_board, "cam_T_board")
    rot, trans = axxb_residuals(T, tcp_T_cam, C)
    boards = board_in_base(T, tcp_T_cam, C)
    s_mm, s_deg = spread(boards)
    methods = dict(result.methods)
    methods[method] = tcp_T_cam
    agreement = {m: pose_error(Xm, tcp_T_cam) for m, Xm in methods.items() if m != method}
    return HandEyeResult(tcp_T_cam, method, result.n_poses, float(np.sqrt(np.mean(rot ** 2))),
                         float(np.sqrt(np.mean(trans ** 2))), s_mm, s_deg, mean_pose(boards), result.diversity,
                         methods, agreement, result.held_out_mm, result.held_out_deg, list(result.view_indices))


def held_out_error(base_T_tcp, cam_T_board, method: str = "tsai", folds: int = 5) -> tuple[float, float]:
    """k-fold: solve on the other views, predict each held-out view's ``cam_T_board``; RMS (mm, deg)."""
    T = _stack(base_T_tcp, "base_T_tcp")
    C = _stack(cam_T_board, "cam_T_board")
    n = len(T)
    folds = min(folds, n)
    errs = []
    for f in range(folds):
        test = np.arange(f, n, folds)
        train = np.setdiff1d(np.arange(n), test)
        if len(train) < 3:
            continue
        try:
            X = solve(T[train], C[train], method)
        except CalibrationError:
            continue
        board = mean_pose(board_in_base(T[train], X, C[train]))
        for i in test:
            predicted = invert(T[i] @ X) @ board
            errs.append(pose_error(predicted, C[i]))
    if not errs:
        return float("nan"), float("nan")
    e = np.asarray(errs)
    return float(np.sqrt(np.mean(e[:, 0] ** 2))), float(np.sqrt(np.mean(e[:, 1] ** 2)))


def calibrate_hand_eye(base_T_tcp, cam_T_board, method: str = "tsai", *, compare: bool = True,
                       max_disagreement_mm: float = 2.0, max_disagreement_deg: float = 0.3,
                       agreement_methods: tuple[str, ...] = ("tsai", "park", "horaud"),
                       min_rotation_deg: float = 3.0, min_axis_spread_deg: float = 5.0,
                       folds: int = 5, view_indices: list[int] | None = None) -> HandEyeResult:
    """Solve, validate and refuse degenerate data.

    ``base_T_tcp``/``cam_T_board``: (N, 4, 4) paired poses of the usable views. Raises
    :class:`CalibrationError` when the data is degenerate (fewer than 3 poses, no rotation,
    rotations about parallel axes) or when the methods in ``agreement_methods`` disagree with the
    chosen one by more than ``max_disagreement_mm`` / ``_deg`` (inconsistent data: a moving
    board, a bad detection, poses not settled). All five methods are computed when ``compare``;
    only ``agreement_methods`` gate the result (Andreff and Daniilidis are reported, not gating:
    they are the least robust to noise).
    """
    T = _stack(base_T_tcp, "base_T_tcp")
    C = _stack(cam_T_board, "cam_T_board")
    if len(T) != len(C):
        raise CalibrationError(f"{len(T)} arm poses but {len(C)} board poses: they must pair up")
    diversity = check_motion(T, 3, min_rotation_deg, min_axis_spread_deg)
    X = solve(T, C, method)
    methods = {method: X}
    if compare:
        for m in METHOD_NAMES:
            if m != method:
                try:
                    methods[m] = solve(T, C, m)
                except CalibrationError:
                    pass  # reported as missing from the comparison
    agreement = {m: pose_error(Xm, X) for m, Xm in methods.items() if m != method}
    bad = {m: e for m, e in agreement.items()
           if m in agreement_methods and (e[0] > max_disagreement_mm or e[1] > max_disagreement_deg)}
    if bad:
        detail = ", ".join(f"{m} {e[0]:.2f} mm / {e[1]:.3f}°" for m, e in bad.items())
        raise CalibrationError(
            f"hand-eye methods disagree with {method} beyond {max_disagreement_mm} mm / {max_disagreement_deg}° "
            f"({detail}): the data is inconsistent; check that the board did not move, that the arm "
            "settled before each capture and that poses are diverse, then capture again")
    rot, trans = axxb_residuals(T, X, C)
    boards = board_in_base(T, X, C)
    s_mm, s_deg = spread(boards)
    ho_mm, ho_deg = held_out_error(T, C, method, folds) if len(T) >= 6 else (float("nan"), float("nan"))
    return HandEyeResult(
        tcp_T_cam=X, method=method, n_poses=len(T),
        axxb_rot_deg=float(np.sqrt(np.mean(rot ** 2))), axxb_trans_mm=float(np.sqrt(np.mean(trans ** 2))),
        board_spread_mm=s_mm, board_spread_deg=s_deg, base_T_board=mean_pose(boards), diversity=diversity,
        methods=methods, agreement=agreement, held_out_mm=ho_mm, held_out_deg=ho_deg,
        view_indices=list(view_indices) if view_indices is not None else list(range(len(T))))


# ---------------------------------------------------------------------------------------------
# refinement on the image evidence


def refine_hand_eye(base_T_tcp, corners: list[np.ndarray], object_points: list[np.ndarray], K: np.ndarray,
                    dist: np.ndarray, tcp_T_cam: np.ndarray, base_T_board: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                                                  float]:
    """Joint least squares of ``tcp_T_cam`` and ``base_T_board`` on the corners' reprojection error.

    Each view's camera is ``base_T_tcp[i] · X``; the board is one rigid pose; residuals are the
    pixel differences of every detected corner (Huber-robust). Starts from a closed-form solution
    (e.g. Tsai's) and returns ``(X, base_T_board, rms_px)``. Where the closed-form methods solve
    rotation first and then translation, this weighs every corner once, so a small rotation error
    does not become translation error over the 0.3 m lever arm to the board.
    """
    import cv2
    from scipy.optimize import least_squares

    T = _stack(base_T_tcp, "base_T_tcp")
    K = np.asarray(K, float)
    dist = np.asarray(dist, float).reshape(-1)

    def unpack(p):
        X = make_T(Rotation.from_rotvec(p[0:3]).as_matrix(), p[3:6]) @ tcp_T_cam
        B = make_T(Rotation.from_rotvec(p[6:9]).as_matrix(), p[9:12]) @ base_T_board
        return X, B

    def residuals(p):
        X, B = unpack(p)
        out = []
        for Ti, uv, obj in zip(T, corners, object_points):
            cam_T_board = invert(Ti @ X) @ B
            rvec, _ = cv2.Rodrigues(cam_T_board[:3, :3])
            proj, _ = cv2.projectPoints(obj, rvec, cam_T_board[:3, 3], K, dist)
            out.append((proj.reshape(-1, 2) - uv).ravel())
        return np.concatenate(out)

    # the corrections are left-multiplied in the TCP and base frames: X = δX · X0, B = δB · B0
    sol = least_squares(residuals, np.zeros(12), loss="huber", f_scale=1.0, x_scale="jac")
    X, B = unpack(sol.x)
    r = residuals(sol.x)
    return X, B, float(np.sqrt(np.mean(r ** 2)))
