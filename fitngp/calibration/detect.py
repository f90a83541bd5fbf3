"""ChArUco detection and per-view board pose (PnP) with its reprojection error.

A view is *usable* when it has at least ``min_corners`` ChArUco corners that are not all on
one line; otherwise it is rejected with the count and the reason (never silently dropped).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fitngp.calibration.config import BoardConfig
from fitngp.camera import Intrinsics
from fitngp.errors import InputError
from fitngp.geometry import make_T


class CalibrationError(InputError):
    """The calibration data cannot give a trustworthy result; the message says what to change."""


@dataclass(frozen=True)
class BoardDetection:
    """ChArUco corners found in one image.

    ``corners``: (N, 2) float64 px; ``ids``: (N,) int corner ids; ``object_points``: (N, 3) the
    same corners in the board frame, m; ``n_markers``: ArUco markers decoded;
    ``image_size``: (width, height).
    """

    corners: np.ndarray
    ids: np.ndarray
    object_points: np.ndarray
    n_markers: int
    image_size: tuple[int, int]

    @property
    def n_corners(self) -> int:
        return int(len(self.ids))


@dataclass(frozen=True)
class ViewResult:
    """One calibration view after detection and PnP.

    ``cam_T_board`` is the board's pose in the camera (target-to-camera), ``None`` when the
    view was rejected; ``reason`` says why ("" when usable).
    """

    index: int
    detection: BoardDetection | None
    cam_T_board: np.ndarray | None
    rms_px: float
    reason: str = ""

    @property
    def ok(self) -> bool:
        return not self.reason

    @property
    def n_corners(self) -> int:
        return 0 if self.detection is None else self.detection.n_corners


class _Detector:
    """A cached CharucoBoard + CharucoDetector for one board config."""

    _cache: dict[BoardConfig, _Detector] = {}

    def __init__(self, cfg: BoardConfig):
        import cv2

        from fitngp.calibration.board import make_board

        self.board = make_board(cfg)
        params = cv2.aruco.CharucoParameters()
        params.tryRefineMarkers = True
        det_params = cv2.aruco.DetectorParameters()
        det_params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self.detector = cv2.aruco.CharucoDetector(self.board, params, det_params)

    @classmethod
    def get(cls, cfg: BoardConfig) -> _Detector:
        if cfg not in cls._cache:
            cls._cache[cfg] = cls(cfg)
        return cls._cache[cfg]


def _gray(image: np.ndarray) -> np.ndarray:
    import cv2

    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise InputError(f"detect_board: expected a uint8 image, got {image.dtype}")
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    raise InputError(f"detect_board: expected an (H, W) or (H, W, 3) image, got shape {image.shape}")


def detect_board(image: np.ndarray, cfg: BoardConfig) -> BoardDetection:
    """Find the ChArUco corners of the board ``cfg`` in ``image`` ((H, W, 3) RGB or (H, W) uint8).

    Never raises for a missing board: the detection then has zero corners.
    """
    gray = _gray(image)
    det = _Detector.get(cfg)
    cc, ci, _mc, mi = det.detector.detectBoard(gray)
    h, w = gray.shape
    n_markers = 0 if mi is None else len(mi)
    if ci is None or len(ci) == 0:
        return BoardDetection(np.zeros((0, 2)), np.zeros(0, int), np.zeros((0, 3)), n_markers, (w, h))
    ids = np.asarray(ci, int).reshape(-1)
    corners = np.asarray(cc, np.float64).reshape(-1, 2)
    obj = np.asarray(det.board.getChessboardCorners(), np.float64).reshape(-1, 3)[ids]
    return BoardDetection(corners, ids, obj, n_markers, (w, h))


def rejection_reason(det: BoardDetection, cfg: BoardConfig, min_corners: int) -> str:
    """Why a detection is unusable ("" if usable)."""
    if det.n_corners == 0:
        if det.n_markers == 0:
            return "board not found (0 markers, 0 corners): is the board in view, lit and in focus?"
        extra = ""
        if cfg.squares_y % 2 == 0 and not cfg.legacy_pattern:
            extra = "; an even row count may need board.legacy_pattern: true (old OpenCV / calib.io boards)"
        return f"{det.n_markers} markers but 0 ChArUco corners (board config does not match the board?{extra})"
    if det.n_corners < min_corners:
        return (f"only {det.n_corners} ChArUco corners (< calibration.min_corners = {min_corners}): "
                "the board is mostly out of view, too far or too oblique")
    if _Detector.get(cfg).board.checkCharucoCornersCollinear(det.ids.reshape(-1, 1).astype(np.int32)):
        return f"{det.n_corners} corners all on one line: no pose from them"
    return ""


def _dist(intr: Intrinsics) -> np.ndarray:
    return np.asarray(intr.dist, np.float64).reshape(-1)


def reprojection_errors(det: BoardDetection, intr: Intrinsics, cam_T_board: np.ndarray) -> np.ndarray:
    """(N,) pixel distances between the detected corners and the board's corners projected at ``cam_T_board``."""
    import cv2

    rvec, _ = cv2.Rodrigues(cam_T_board[:3, :3])
    proj, _ = cv2.projectPoints(det.object_points, rvec, cam_T_board[:3, 3], intr.K, _dist(intr))
    return np.linalg.norm(proj.reshape(-1, 2) - det.corners, axis=1)


def solve_view_pose(det: BoardDetection, intr: Intrinsics) -> tuple[np.ndarray, float]:
    """``(cam_T_board, rms_px)`` by PnP (IPPE for a plane, then Levenberg–Marquardt refinement)."""
    import cv2

    if det.n_corners < 4:
        raise CalibrationError(f"PnP needs at least 4 corners, got {det.n_corners}")
    obj = det.object_points.astype(np.float64)
    img = det.corners.astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, intr.K, _dist(intr), flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        ok, rvec, tvec = cv2.solvePnP(obj, img, intr.K, _dist(intr), flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise CalibrationError("PnP failed on this view")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, intr.K, _dist(intr), rvec, tvec)
    T = make_T(cv2.Rodrigues(rvec)[0], tvec.reshape(3))
    err = reprojection_errors(det, intr, T)
    return T, float(np.sqrt(np.mean(err ** 2)))


def analyse_view(index: int, image: np.ndarray, cfg: BoardConfig, intr: Intrinsics | None,
                 min_corners: int = 8, max_rms_px: float = 2.0) -> ViewResult:
    """Detect, check and (when ``intr`` is given) solve the board pose of one view."""
    det = detect_board(image, cfg)
    reason = rejection_reason(det, cfg, min_corners)
    if reason or intr is None:
        return ViewResult(index, det, None, float("nan"), reason)
    T, rms = solve_view_pose(det, intr)
    if rms > max_rms_px:
        return ViewResult(index, det, T, rms, f"PnP reprojection RMS {rms:.2f} px > {max_rms_px} px "
                                              "(blur, wrong intrinsics or a misdetection)")
    return ViewResult(index, det, T, rms)


def with_pose(view: ViewResult, intr: Intrinsics, max_rms_px: float = 2.0) -> ViewResult:
    """The same usable view with its PnP pose (re)solved under ``intr`` (e.g. after calibrating intrinsics)."""
    if view.detection is None or (view.reason and view.cam_T_board is None):
        return view
    T, rms = solve_view_pose(view.detection, intr)
    reason = "" if rms <= max_rms_px else f"PnP reprojection RMS {rms:.2f} px > {max_rms_px} px"
    return ViewResult(view.index, view.detection, T, rms, reason)
