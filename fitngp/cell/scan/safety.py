"""Safety checks on a planned motion, run before anything is sent to the arm.

Every sample of every segment (at the control period, 2 ms) is checked: joints within their
limits; joint speed, acceleration and jerk within the motion limits (the recorded ``qd``/``qdd``
and finite differences of ``q``, so a trajectory cannot understate its own speed); the TCP and the
camera (nominal FK · nominal hand-eye) inside the workspace box and above the table plus the
margin, as are the elbow and wrist points; and the plan starts where the arm actually is
(0.01 rad). A failing check raises :class:`UnsafePlan` naming the view, the sample and the limit.
FK runs vectorised (``batch_fk``): ~60 000 samples of a 78-view scan take well under a second.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fitngp.cell.scan.ik import batch_fk
from fitngp.drivers.base import JointTrajectory, LimitViolation, MotionLimits

START_TOLERANCE_RAD = 0.01
# relative slack on the motion limits for floating-point noise in the sampled profile
LIMIT_SLACK = 1e-6


class UnsafePlan(LimitViolation):
    """A plan failed a safety check; nothing was sent. The message names the view and the limit."""

    hint = "re-plan the scan (check the scan radius, centre, workspace box and motion limits)"


class StartMismatch(UnsafePlan):
    """The plan does not start where the arm is (it moved since planning)."""

    hint = "re-plan from the arm's actual joints"


@dataclass(frozen=True)
class Workspace:
    """The safe volume: a box in the base frame and a table plane with a margin."""

    box_min: np.ndarray
    box_max: np.ndarray
    table_z: float
    table_margin: float

    @classmethod
    def from_cell(cls, cell) -> Workspace:
        return cls(np.asarray(cell.workspace_min, float), np.asarray(cell.workspace_max, float),
                   float(cell.table_z), float(cell.table_margin))

    def violation(self, points: np.ndarray, what: str) -> tuple[int, str] | None:
        """First sample (index, message) where ``points`` (T, 3) leave the safe volume, or None."""
        floor = self.table_z + self.table_margin
        low = points[:, 2] < floor
        outside = np.any((points < self.box_min) | (points > self.box_max), axis=1)
        bad = low | outside
        if not bad.any():
            return None
        i = int(np.argmax(bad))
        p = points[i]
        if low[i]:
            return i, (f"{what} at z = {p[2] * 1000:.0f} mm, below the table plus margin "
                       f"({floor * 1000:.0f} mm)")
        return i, (f"{what} at ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m leaves the workspace box "
                   f"{self.box_min.tolist()}..{self.box_max.tolist()}")


def check_limits(traj: JointTrajectory, limits: MotionLimits, label: str) -> None:
    """Joint position, speed, acceleration and jerk limits on every sample; raises UnsafePlan."""
    q, qd, qdd, dt = traj.q, traj.qd, traj.qdd, traj.dt
    if q.ndim != 2 or q.shape[1] != 6 or qd.shape != q.shape or qdd.shape != q.shape:
        raise UnsafePlan(f"{label}: trajectory arrays must be (T, 6); got {q.shape}, {qd.shape}, {qdd.shape}")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(qdd))):
        raise UnsafePlan(f"{label}: trajectory holds non-finite values")
    lo = q < limits.lower - 1e-12
    hi = q > limits.upper + 1e-12
    if lo.any() or hi.any():
        i, j = np.argwhere(lo | hi)[0]
        raise UnsafePlan(f"{label}: sample {i}: joint {j + 1} at {q[i, j]:.4f} rad is outside its limits "
                         f"[{limits.lower[j]:.4f}, {limits.upper[j]:.4f}]")
    checks = [("speed", np.abs(qd), limits.velocity, "rad/s"),
              ("acceleration", np.abs(qdd), limits.acceleration, "rad/s²")]
    if len(q) > 1:
        checks.append(("speed (from positions)", np.abs(np.diff(q, axis=0)) / dt, limits.velocity, "rad/s"))
        checks.append(("jerk", np.abs(np.diff(qdd, axis=0)) / dt, limits.jerk, "rad/s³"))
    for name, values, limit, unit in checks:
        limit = np.broadcast_to(limit, 6)
        over = values > limit * (1 + LIMIT_SLACK) + 1e-9
        if over.any():
            i, j = np.argwhere(over)[0]
            raise UnsafePlan(f"{label}: sample {i}: joint {j + 1} {name} {values[i, j]:.4f} {unit} exceeds "
                             f"the limit {limit[j]:.4f} {unit}")


def check_clearance(q: np.ndarray, tcp_T_cam: np.ndarray, workspace: Workspace, label: str,
                    model: str = "ur5e") -> None:
    """TCP, camera, elbow and wrist of every sample ``q`` (T, 6) inside the safe volume."""
    T, joints = batch_fk(q, model, with_joints=True)
    cam = T[:, :3, :3] @ tcp_T_cam[:3, 3] + T[:, :3, 3]
    for what, pts in (("TCP", T[:, :3, 3]), ("camera", cam), ("elbow", joints[:, 1]),
                      ("wrist 1", joints[:, 2]), ("wrist 2", joints[:, 3]), ("wrist 3", joints[:, 4])):
        hit = workspace.violation(pts, what)
        if hit is not None:
            raise UnsafePlan(f"{label}: sample {hit[0]}: {hit[1]}")


def check_start(start_q: np.ndarray, actual_q: np.ndarray) -> None:
    """The plan's first sample equals the arm's actual joints within 0.01 rad; raises StartMismatch."""
    d = np.abs(np.asarray(start_q, float) - np.asarray(actual_q, float))
    if d.max() > START_TOLERANCE_RAD:
        j = int(np.argmax(d))
        raise StartMismatch(f"the plan starts {np.degrees(d[j]):.2f}° away from the arm's actual joint {j + 1} "
                            f"(allowed {np.degrees(START_TOLERANCE_RAD):.2f}°)")
