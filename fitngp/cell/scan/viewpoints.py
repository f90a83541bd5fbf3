"""Hemispherical scan viewpoints and the paper's reduced scans.

Every camera sits on a hemisphere (``ScanConfig.centre``, ``radius``) on elevation rings and
looks at the centre. Image "up" is the same rule for every view (``ScanConfig.image_up``) so the
wrist does not spin from one view to the next:

- ``"toward_base"`` (default): image up points toward the robot base (base-frame −x, projected
  on the image plane); ``"away_from_base"`` the opposite. Around a ring the camera then keeps
  nearly the same roll relative to the flange, so wrist 3 moves a little per view instead of
  turning a full circle per ring. With the default mount (camera 6 cm to the flange's −y, so
  the flange lies toward image down) ``toward_base`` keeps the flange on the camera's far side from the
  base, which is what makes the low views over the base reachable for a UR5e.
- ``"zenith"``: image up points to the sky (level horizon), the usual photographer's choice;
  wrist 3 then turns once per ring.

View indices refer to the FULL set (ring by ring, azimuth increasing), so a reduced scan, a
resumed scan and the dataset all name a view the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fitngp.cell.config import ScanConfig
from fitngp.geometry import look_at


@dataclass(frozen=True)
class Viewpoint:
    """One camera pose of the scan. ``base_T_cam``: 4×4, OpenCV axes, metres."""

    index: int
    ring: int
    elevation_deg: float
    azimuth_deg: float
    base_T_cam: np.ndarray

    @property
    def position(self) -> np.ndarray:
        return self.base_T_cam[:3, 3]

    @property
    def direction(self) -> np.ndarray:
        """Unit vector from the centre to the camera."""
        return -self.base_T_cam[:3, 2]


_UP_HINTS = {"toward_base": (-1.0, 0.0, 0.0), "away_from_base": (1.0, 0.0, 0.0), "zenith": (0.0, 0.0, 1.0)}


def hemisphere_viewpoints(scan: ScanConfig) -> list[Viewpoint]:
    """The full set of viewpoints: ring by ring (config order), azimuth increasing within a ring.

    Azimuth 0 is the base-frame +x direction from the centre (the far side of the table, seen from
    the robot); consecutive rings are offset by half a step so that views interleave.
    """
    centre = np.asarray(scan.centre, float)
    up = np.asarray(_UP_HINTS[scan.image_up], float)
    out: list[Viewpoint] = []
    span = scan.azimuth_span_deg
    full_circle = span >= 360.0 - 1e-9
    for ring, (elev, n) in enumerate(zip(scan.elevations_deg, scan.views_per_ring)):
        if n <= 0:
            continue
        step = span / n if full_circle else (span / (n - 1) if n > 1 else 0.0)
        start = scan.azimuth_start_deg + (0.5 * step if (full_circle and ring % 2) else 0.0)
        if not full_circle:
            start = scan.azimuth_start_deg - span / 2.0 if n > 1 else scan.azimuth_start_deg
        for j in range(n):
            az = start + j * step
            e, a = np.radians(elev), np.radians(az)
            direction = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
            eye = centre + scan.radius * direction
            hint = up
            # the hint must not be parallel to the viewing direction
            if abs(np.dot(direction, hint)) > 0.999:
                hint = np.array([1.0, 0.0, 0.0]) if abs(direction[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
            out.append(Viewpoint(len(out), ring, float(elev), float(az % 360.0), look_at(eye, centre, hint)))
    return out


def random_subset(views: list[Viewpoint], n: int, seed: int = 0) -> list[Viewpoint]:
    """``n`` views drawn at random (without replacement) from ``views``, kept in index order."""
    if n <= 0 or n >= len(views):
        return list(views)
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.choice(len(views), size=n, replace=False))
    return [views[i] for i in pick]


def reference_view(views: list[Viewpoint], index: int = -1) -> Viewpoint:
    """The reference view for limited coverage: ``index`` or, when -1, the highest view."""
    if index >= 0:
        for v in views:
            if v.index == index:
                return v
        raise ValueError(f"reference_view: no view with index {index} (the scan has {len(views)})")
    return max(views, key=lambda v: (v.elevation_deg, -v.index))


def within_coverage(views: list[Viewpoint], reference: Viewpoint, angle_deg: float) -> list[Viewpoint]:
    """The views whose direction from the centre is within ``angle_deg`` of the reference's."""
    c = np.cos(np.radians(angle_deg))
    return [v for v in views if float(np.dot(v.direction, reference.direction)) >= c - 1e-12]


def select_viewpoints(scan: ScanConfig) -> list[Viewpoint]:
    """The scan's viewpoints after the reduced-scan options (coverage first, then N random)."""
    views = hemisphere_viewpoints(scan)
    if scan.coverage_deg > 0:
        views = within_coverage(views, reference_view(views, scan.reference_view), scan.coverage_deg)
    if scan.views > 0:
        views = random_subset(views, scan.views, scan.seed)
    return views
