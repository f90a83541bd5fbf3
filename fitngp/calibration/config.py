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
    board_yaw_deg: float = option(0.0, "turn of the board's x axis from the base's x about the table normal, deg",
                                  ge=-180, le=180)
    out: str = option("runs/calibration", "folder for the saved result (relative: under the current directory)")
    current: str = option("runs/calibration/current.yaml",
                          "record of the cell's current calibration, written on every save and read by "
                          "camera.hand_eye_file: current (relative: under the current directory)")
    intrinsics: str = option("calibrate", "'calibrate' from the board views, or 'factory' (the camera's own)",
                             choices=("calibrate", "factory"))
    distortion_model: str = option("k1k2", "free distortion terms when calibrating intrinsics",
                                   choices=("none", "k1k2", "k1k2p1p2", "k1k2p1p2k3"))
    distance_m: tuple[float, float] = option((0.30, 0.40), "camera-to-board distance range of planned poses, m",
                                             gt=0.05, le=2.0)
    max_angle_deg: float = option(25.0, "planned poses turn up to ± this about each camera axis, deg",
                                  gt=0, le=45)
    min_separation_mm: float = option(20.0, "poses closer than this AND min_separation_deg are duplicates, mm",
                                      ge=0)
    min_separation_deg: float = option(5.0, "see min_separation_mm, deg", ge=0)
    plan_seed: int = option(0, "seed of the pose planner", ge=0)
    max_pnp_rms_px: float = option(2.0, "views whose PnP reprojection RMS exceeds this are rejected, px", gt=0)
    min_rotation_deg: float = option(3.0, "pose pairs rotating less than this do not count as rotations, deg",
                                     gt=0)
    min_axis_spread_deg: float = option(5.0, "refuse when all rotation axes lie within this of one axis, deg",
                                        gt=0)
    max_disagreement_mm: float = option(2.0, "refuse when Park/Horaud differ from the chosen method by more, mm",
                                        gt=0)
    max_disagreement_deg: float = option(0.3, "the same, deg", gt=0)
    refine: bool = option(False, "save the reprojection-refined hand-eye instead of the closed-form method's "
                                 "(always reported as 'refined')")
