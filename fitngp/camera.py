"""Camera data at the bottom of the package: the pinhole ``Intrinsics`` and the camera-frame
conventions, shared by the drivers, calibration, fitting, the simulator and the dataset format.

Cameras are OpenCV-style inside (x right, y down, z forward). ``transforms.json`` stores OpenGL
camera axes (x right, y up, z backward), camera-to-world; :func:`cam_to_gl` / :func:`gl_to_cam`
convert between the two. Plain data and numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# OpenCV camera (x right, y down, z forward) → OpenGL camera (x right, y up, z backward)
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera with OpenCV distortion ``[k1, k2, p1, p2, k3]`` at ``width``×``height``."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=float)

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera resized to ``width``×``height`` (pixel-centre convention)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
                          width, height, self.dist)


def cam_to_gl(base_T_cam: np.ndarray) -> np.ndarray:
    """An OpenCV camera pose (``base_T_cam``) → a ``transforms.json`` matrix (OpenGL axes)."""
    return base_T_cam @ CV_TO_GL


def gl_to_cam(transform_matrix: np.ndarray) -> np.ndarray:
    """A ``transforms.json`` matrix (OpenGL axes) → the OpenCV camera pose ``base_T_cam``."""
    return transform_matrix @ CV_TO_GL
