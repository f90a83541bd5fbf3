"""Run a checked scan plan: move, settle, capture, record, write — one view at a time.

For each planned move: ``arm.execute`` (the trajectory ends with the settle time at rest), then
``camera.capture()``, then the joint reading; the camera pose the cell believes is
``base_T_cam = FK_nominal(q) · tcp_T_cam_nominal``, written with the frame (joints, ``base_T_tcp``)
by :class:`fitngp.dataset.DatasetWriter` (image, then ``transforms.json`` replaced atomically).

Faults (ProtectiveStop, ArmDisconnected, StaleState, CameraTimeout, ...) propagate as the typed
exceptions they are, after everything captured is on disk. Running again on the same folder
resumes: the views already in the dataset are skipped and the rest is re-planned from the arm's
ACTUAL joints with the same joint goals, so the dataset ends as an uninterrupted one would.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fitngp.cell.scan.plan import ScanPlan, SkippedView, check_plan
from fitngp.cell.scan.safety import START_TOLERANCE_RAD
from fitngp.dataset import DatasetWriter
from fitngp.drivers.base import Arm, ArmFault, Camera, Frame
from fitngp.drivers.kinematics import Kinematics

# after a move the reading must be this close to the planned goal, or the pose would be wrong
GOAL_TOLERANCE_RAD = 0.01

Progress = Callable[..., None]


@dataclass
class ScanResult:
    """What a scan left: ``complete`` when every planned view is on disk."""

    complete: bool
    out_dir: Path
    captured: list[int]
    """view indices in the dataset now (earlier runs included)"""
    new: list[int]
    """view indices captured by this call"""
    skipped: list[SkippedView] = field(default_factory=list)
    plan: ScanPlan | None = None


def _notify(progress: Progress | None, k: int, n: int, view_index: int, message: str) -> None:
    if progress is not None:
        progress(k, n, view_index=view_index, message=message)


def run_scan(arm: Arm, camera: Camera, plan: ScanPlan, out_dir: str | Path, *,
             progress: Progress | None = None, should_stop: Callable[[], bool] | None = None,
             on_frame: Callable[[int, Frame, np.ndarray], None] | None = None,
             before_view: Callable[[int], None] | None = None, meta_key: str = "scan") -> ScanResult:
    """Execute ``plan`` and write the dataset to ``out_dir`` (resuming what is there).

    ``progress(k, n, view_index=..., message=...)`` is called before each move and after each
    capture (k views of n on disk). ``should_stop()`` is polled between views: when it returns
    True the scan returns ``complete=False`` with everything captured so far on disk.
    ``on_frame(view_index, frame, base_T_cam)`` sees each frame after it is written (the
    simulated cell writes its ground truth there). ``before_view(view_index)`` is called before
    each move (the simulated cell keys its faults and noise by the view). ``meta_key``: the
    dataset extra that records the plan (``scan``; a rescan round adds its own beside it).

    Raises UnsafePlan / StartMismatch (nothing moved) and the arm's and camera's faults.
    """
    out_dir = Path(out_dir)
    intr = camera.intrinsics()
    meta = {"tcp_T_cam": np.asarray(plan.tcp_T_cam, float).tolist(),
            meta_key: {"views_planned": sorted({w.view.index for w in plan.waypoints}),
                     "skipped": [{"view_index": s.index, "reason": s.reason} for s in plan.skipped]}}
    writer = DatasetWriter(out_dir, intr, meta=meta)
    have = writer.captured_views()
    actual = np.asarray(arm.joint_positions(), float)
    if (have & set(plan.view_indices)) or np.abs(plan.start_q - actual).max() > START_TOLERANCE_RAD:
        plan = plan.replan(actual, have)  # re-plan from where the arm really is, without what is on disk
    check_plan(plan, actual)
    kin = Kinematics(plan.model)
    reachable = {w.view.index for w in plan.waypoints}
    n = len(plan.moves) + len(have & reachable)
    k = len(have & reachable)
    new: list[int] = []
    for move in plan.moves:
        vi = move.view_index
        if should_stop is not None and should_stop():
            _notify(progress, k, n, vi, "scan stopped; resume continues at this view")
            return ScanResult(False, out_dir, sorted(writer.captured_views()), new, plan.skipped, plan)
        _notify(progress, k, n, vi, f"moving to view {vi}")
        if before_view is not None:
            before_view(vi)
        arm.execute(move.trajectory)
        frame = camera.capture()
        state = arm.joint_state()
        q = np.asarray(state.q, float)
        off = np.abs(q - move.waypoint.q).max()
        if off > GOAL_TOLERANCE_RAD:
            raise ArmFault(f"after the move to view {vi} the arm is {np.degrees(off):.2f}° from the planned goal",
                           hint="check the arm, then resume (the scan re-plans from where it is)")
        base_T_tcp = kin.fk(q)
        base_T_cam = base_T_tcp @ plan.tcp_T_cam
        writer.add(frame.image, base_T_cam, vi,
                   extra={"joints": q.tolist(), "base_T_tcp": base_T_tcp.tolist(),
                          "timestamp": float(frame.timestamp), "exposure_us": float(frame.exposure_us)})
        new.append(vi)
        k += 1
        if on_frame is not None:
            on_frame(vi, frame, base_T_cam)
        _notify(progress, k, n, vi, f"captured view {vi} ({k}/{n})")
    return ScanResult(True, out_dir, sorted(writer.captured_views()), new, plan.skipped, plan)
