"""Rest-to-rest, time-optimal, jerk-limited joint segments with ruckig (community edition).

The community edition has no intermediate waypoints (HARDWARE.md), and a stop-and-capture scan
rests at every view anyway, so each segment starts and ends at rest. Durations are discretised
to the control period (``DurationDiscretization.Discrete``) so the last sample lands exactly on
the goal; ruckig keeps the profile within the limits for the stretched duration.
"""

from __future__ import annotations

import numpy as np

from fitngp.drivers.base import JointTrajectory, MotionLimits
from fitngp.drivers.config import ArmConfig


class TrajectoryError(RuntimeError):
    """ruckig could not plan a segment (limits or positions invalid)."""


def motion_limits(arm: ArmConfig) -> MotionLimits:
    """The arm config's limits as (6,) arrays."""
    return MotionLimits(lower=np.asarray(arm.joint_lower, float), upper=np.asarray(arm.joint_upper, float),
                        velocity=np.full(6, arm.max_velocity), acceleration=np.full(6, arm.max_acceleration),
                        jerk=np.full(6, arm.max_jerk))


def rest_to_rest(q0: np.ndarray, q1: np.ndarray, limits: MotionLimits, dt: float,
                 dwell_s: float = 0.0) -> JointTrajectory:
    """A time-optimal jerk-limited move from ``q0`` to ``q1`` (6,) rad, sampled every ``dt`` s, then
    ``dwell_s`` of rest at ``q1`` (the settle time before a capture)."""
    from ruckig import DurationDiscretization, InputParameter, Result, Ruckig, Trajectory

    q0 = np.asarray(q0, float)
    q1 = np.asarray(q1, float)
    otg = Ruckig(6, dt)
    inp = InputParameter(6)
    inp.current_position = q0.tolist()
    inp.current_velocity = [0.0] * 6
    inp.current_acceleration = [0.0] * 6
    inp.target_position = q1.tolist()
    inp.target_velocity = [0.0] * 6
    inp.target_acceleration = [0.0] * 6
    inp.max_velocity = np.broadcast_to(limits.velocity, 6).tolist()
    inp.max_acceleration = np.broadcast_to(limits.acceleration, 6).tolist()
    inp.max_jerk = np.broadcast_to(limits.jerk, 6).tolist()
    inp.duration_discretization = DurationDiscretization.Discrete
    traj = Trajectory(6)
    result = otg.calculate(inp, traj)
    if result not in (Result.Working, Result.Finished):
        raise TrajectoryError(f"ruckig could not plan the move ({result})")
    n = int(round(traj.duration / dt))
    q = np.empty((n + 1, 6))
    qd = np.empty((n + 1, 6))
    qdd = np.empty((n + 1, 6))
    for i in range(n + 1):
        p, v, a = traj.at_time(min(i * dt, traj.duration))
        q[i], qd[i], qdd[i] = p, v, a
    q[-1], qd[-1], qdd[-1] = q1, 0.0, 0.0  # exactly at rest on the goal
    k = int(round(dwell_s / dt))
    if k:
        q = np.vstack([q, np.repeat(q1[None], k, axis=0)])
        qd = np.vstack([qd, np.zeros((k, 6))])
        qdd = np.vstack([qdd, np.zeros((k, 6))])
    return JointTrajectory(q=q, qd=qd, qdd=qdd, dt=dt)
