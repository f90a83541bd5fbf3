"""Calibration configs: the ChArUco board and the calibration run."""

from __future__ import annotations

from dataclasses import dataclass

from fitngp.options import option


@dataclass(frozen=True)
class BoardConfig:
    """A ChArUco board."""

    squares_x: int = option(7, "squares along x (columns)", ge=3, le=40)
    squares_y: int = option(5, "squares along y (rows)", ge=3, le=40)
    square_m: float = option(0.03, "square side, m", gt=0, le=0.5)
    marker_m: float = option(0.022, "marker side, m (smaller than the square)", gt=0, le=0.5)
    dictionary: str = option("DICT_5X5_100", "ArUco dictionary name (cv2.aruco.DICT_*)")
    legacy_pattern: bool = option(False, "boards from old OpenCV / calib.io with an even row count")

    def check(self) -> None:
        if self.marker_m >= self.square_m:
            raise ValueError("marker_m: the marker must be smaller than the square")


@dataclass(frozen=True)
class CalibrationConfig:
    """The calibration run."""

    poses: int = option(20, "planned arm poses around the board", ge=3, le=100)
    method: str = option("tsai", "hand-eye method", choices=("tsai", "park", "horaud", "andreff", "daniilidis"))
    min_corners: int = option(8, "views with fewer ChArUco corners are rejected", ge=4)
    board_centre: tuple[float, float, float] = option((0.45, 0.0, 0.0), "where the board lies (base), m")
    out: str = option("calibration", "folder for the saved result")
