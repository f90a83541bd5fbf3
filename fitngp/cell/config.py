"""Cell-level configs: the run itself and the scan."""

from __future__ import annotations

from dataclasses import dataclass

from fitngp.options import option


@dataclass(frozen=True)
class CellConfig:
    """The cell: where the table is, the safe workspace, where runs go."""

    name: str = option("sim-cell", "a name for this cell, written into every run")
    runs_dir: str = option("runs", "folder that receives one run folder per run")
    table_z: float = option(0.0, "height of the table plane in the base frame, m", ge=-2, le=2)
    table_margin: float = option(0.05, "TCP and camera stay this far above the table, m", ge=0, le=1)
    workspace_min: tuple[float, float, float] = option((-0.9, -0.9, -0.05), "workspace box lower corner (base), m")
    workspace_max: tuple[float, float, float] = option((0.9, 0.9, 1.2), "workspace box upper corner (base), m")
    stages: tuple[str, ...] = option(("scan", "field", "propose", "fit", "report"),
                                     "stages to run, in order (calibrate may be added first)")

    def check(self) -> None:
        for lo, hi in zip(self.workspace_min, self.workspace_max):
            if lo >= hi:
                raise ValueError("workspace_min: each lower corner must be below workspace_max")


@dataclass(frozen=True)
class ScanConfig:
    """The hemispherical scan."""

    centre: tuple[float, float, float] = option((0.45, 0.0, 0.0), "point every view looks at (base), m")
    radius: float = option(0.30, "camera distance from the centre, m", gt=0.05, le=2.0)
    elevations_deg: tuple[float, ...] = option((35.0, 50.0, 65.0, 80.0), "elevation of each ring, deg")
    views_per_ring: tuple[int, ...] = option((24, 22, 18, 14), "views on each ring (78 in all by default)")
    azimuth_span_deg: float = option(360.0, "azimuth range covered by the rings, deg", gt=0, le=360)
    settle_s: float = option(0.15, "time the arm rests before each capture, s", ge=0, le=5)
    min_views: int = option(20, "fewest reachable views a scan may run with", ge=1)
    views: int = option(0, "use N random views of the full set (0 = all)", ge=0)
    coverage_deg: float = option(0.0, "keep only views within this angle of the reference view (0 = all)",
                                 ge=0, le=180)
    seed: int = option(0, "seed for random view subsets", ge=0)

    def check(self) -> None:
        if len(self.elevations_deg) != len(self.views_per_ring):
            raise ValueError("views_per_ring: needs one entry per elevation ring")
        for e in self.elevations_deg:
            if not 0 < e <= 90:
                raise ValueError("elevations_deg: each elevation must be in (0, 90] degrees")
