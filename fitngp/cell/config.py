"""Cell-level configs: the run itself and the scan."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from fitngp.options import option

STAGE_NAMES = ("calibrate", "scan", "field", "propose", "fit", "rescan", "report")
JOB_STAGE_NAMES = ("scan", "field", "propose", "fit", "rescan", "report")


@dataclass(frozen=True)
class CellConfig:
    """The cell: where the table is, the safe workspace, where runs go."""

    name: str = option("sim-cell", "a name for this cell, written into every run")
    runs_dir: str = option("runs", "folder that receives one run folder per run")
    table_z: float = option(0.0, "height of the table plane in the base frame, m", ge=-2, le=2)
    table_margin: float = option(0.05, "TCP and camera stay this far above the table, m", ge=0, le=1)
    workspace_min: tuple[float, float, float] = option((-0.9, -0.9, -0.05), "workspace box lower corner (base), m")
    workspace_max: tuple[float, float, float] = option((0.9, 0.9, 1.2), "workspace box upper corner (base), m")
    stages: tuple[str, ...] = option(JOB_STAGE_NAMES,
                                     "the job's stages as the UI shows them; the job always runs all of them in "
                                     "this order, so another list is refused (nothing would read it)")

    def check(self) -> None:
        for s in self.stages:
            if s not in STAGE_NAMES:
                raise ValueError(f"stages: unknown stage {s!r}; allowed: {', '.join(STAGE_NAMES)}")
        if tuple(self.stages) != JOB_STAGE_NAMES:
            raise ValueError(f"stages: the job always runs {' → '.join(JOB_STAGE_NAMES)}; nothing reads another "
                             "list: remove the key (to rerun one stage on saved data: fitngp run --resume RUN; to "
                             "fit a dataset alone: fitngp fit; to calibrate: fitngp calibrate)")
        for lo, hi in zip(self.workspace_min, self.workspace_max):
            if lo >= hi:
                raise ValueError("workspace_min: each lower corner must be below workspace_max")


@dataclass(frozen=True)
class ScanConfig:
    """The hemispherical scan."""

    centre: tuple[float, float, float] = option((0.45, 0.0, 0.0), "point every view looks at (base), m")
    radius: float = option(0.30, "camera distance from the centre, m", gt=0.05, le=2.0)
    elevations_deg: tuple[float, ...] = option(
        (45.0, 57.0, 69.0, 81.0), "elevation of each ring, deg (at radius 0.3 a UR5e reaches every view down "
        "to ~45° on one arm branch; lower rings lose the views over its own base)")
    views_per_ring: tuple[int, ...] = option((24, 22, 18, 14), "views on each ring (78 in all by default)")
    azimuth_span_deg: float = option(360.0, "azimuth range covered by the rings, deg", gt=0, le=360)
    settle_s: float = option(0.15, "time the arm rests before each capture, s", ge=0, le=5)
    min_views: int = option(20, "fewest reachable views a scan may run with", ge=1)
    views: int = option(0, "use N random views of the full set (0 = all)", ge=0)
    coverage_deg: float = option(0.0, "keep only views within this angle of the reference view (0 = all)",
                                 ge=0, le=180)
    seed: int = option(0, "seed for random view subsets", ge=0)
    reference_view: int = option(-1, "view index the coverage angle is measured from (-1 = the highest view)",
                                 ge=-1)
    image_up: Literal["toward_base", "away_from_base", "zenith"] = option(
        "toward_base", "image 'up' of every view: 'toward_base' (the wrist barely turns and, with the default "
        "mount, the flange stays on the far side of the camera, which keeps low views over the base "
        "reachable), 'away_from_base', or 'zenith' (level horizon: wrist 3 turns once per ring)")
    azimuth_start_deg: float = option(0.0, "azimuth of each ring's first view (0 = base +x), deg", ge=-360, le=360)
    capture_s: float = option(0.05, "time one capture takes at rest (exposure + transfer), s; "
                                    "used for the scan-time estimate", ge=0, le=5)
    ik_max_joint_step_rad: float = option(
        2.0, "an IK solution further than this from the previous waypoint (any joint) is a wrist or "
             "elbow flip and the view is skipped, rad", gt=0, le=6.3)

    def check(self) -> None:
        if len(self.elevations_deg) != len(self.views_per_ring):
            raise ValueError("views_per_ring: needs one entry per elevation ring")
        for e in self.elevations_deg:
            if not 0 < e <= 90:
                raise ValueError("elevations_deg: each elevation must be in (0, 90] degrees")
        total = sum(self.views_per_ring)
        if total < self.min_views:
            raise ValueError(f"views_per_ring: {total} views in all, fewer than min_views = {self.min_views}; "
                             "add views or lower min_views")
        if 0 < self.views < self.min_views:
            raise ValueError(f"views: {self.views} is below min_views = {self.min_views}; use at least "
                             f"{self.min_views} (0 = all) or lower min_views")


@dataclass(frozen=True)
class RescanConfig:
    """Look again where the fit is unsure: next-best-view rescans after the fit (docs/cell.md)."""

    rounds: int = option(0, "at most this many rescan rounds after the fit (0 = off, the default: a rescan "
                            "moves the arm again and adds minutes to the job)", ge=0, le=10)
    budget_s: float = option(900.0, "no new round starts after this many seconds of rescanning", gt=0)
    confidence_threshold: float = option(0.9, "objects whose confidence is below this are looked at again",
                                         ge=0, le=1)
    max_views: int = option(12, "views added per round at most", ge=1, le=60)
    max_total_views: int = option(20, "views added per job at most (all rounds)", ge=1, le=200)
    views_per_target: int = option(4, "views per unsure object or region per round at most", ge=1)
    min_gain: float = option(0.05, "a view is added only where it covers this share of what its target lacks",
                             ge=0, le=1)
    elevations_deg: tuple[float, ...] = option((30.0, 45.0, 60.0, 75.0, 88.0),
                                               "candidate view elevations around each target, deg")
    azimuths: int = option(12, "candidate azimuths per elevation", ge=1, le=72)
    radii_m: tuple[float, ...] = option((0.30, 0.22), "candidate camera distances from the target, m")
    unexplained: bool = option(True, "a cluster no model explains is a reason to look")
    region_min_views: int = option(2, "search-box floor cells seen well by fewer views are a reason to look "
                                      "(0 = ignore the floor)", ge=0)
    region_cell_m: float = option(0.02, "size of the floor cells of the search box, m", gt=0.002, le=0.1)
    max_regions: int = option(2, "badly seen regions looked at per round at most", ge=0)

    def check(self) -> None:
        for e in self.elevations_deg:
            if not 5 <= e <= 90:
                raise ValueError("elevations_deg: each elevation must be in [5, 90] degrees")
        if not self.radii_m or any(not 0.1 <= r <= 1.0 for r in self.radii_m):
            raise ValueError("radii_m: give at least one distance, each in [0.1, 1.0] m")
