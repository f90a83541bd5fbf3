"""The scan: hemispherical viewpoints, IK waypoints, jerk-limited ruckig segments, safety checks
and execution into a posed-image dataset (docs/scan.md).

``plan_scan(config, start_q) -> ScanPlan`` (checked, nothing moves) and
``run_scan(arm, camera, plan, out_dir, progress=..., should_stop=...) -> ScanResult``.
"""

from fitngp.cell.scan.execute import ScanResult, run_scan
from fitngp.cell.scan.plan import NotEnoughViews, ScanPlan, SkippedView, check_plan, plan_scan
from fitngp.cell.scan.safety import StartMismatch, UnsafePlan

__all__ = ["plan_scan", "run_scan", "ScanResult", "check_plan", "ScanPlan", "SkippedView", "NotEnoughViews",
           "UnsafePlan", "StartMismatch"]
