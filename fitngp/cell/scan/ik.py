"""Inverse kinematics for scan viewpoints: damped least squares on the pinocchio model.

``IKSolver.solve(base_T_tcp, seed)`` iterates ``dq = Jᵀ (J Jᵀ + λ² I)⁻¹ e`` (Levenberg–Marquardt
damping that grows with the error, so it stays stable near singularities and converges
quadratically near the goal) with the joints clamped to their limits. It is seeded from the
previous waypoint, and when a direct solve fails or lands on another branch it follows the pose
from the seed's pose to the target in small steps (continuation), which keeps the elbow and wrist
on the seed's branch. A solution that still flips (wrist 2 through zero, elbow through zero, or any
joint further than ``max_joint_step`` from the seed) is refused with the reason.

``batch_fk`` is the same DH model vectorised over many joint samples (the safety checks run
FK on every 2 ms sample of a scan: ~60 000 of them); a test checks it against pinocchio.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from fitngp.drivers.kinematics import DH, MODELS, Kinematics

# A wrist-2 angle this close to 0 or π is a wrist singularity (wrist 1 and 3 axes align): joint
# speeds blow up near it, so views that need it are refused.
WRIST_SINGULAR_RAD = np.radians(5.0)


@dataclass(frozen=True)
class IKResult:
    """An IK answer: ``ok`` with ``q`` (6,) rad, or not ok with the ``reason`` (for the operator)."""

    ok: bool
    q: np.ndarray
    position_error_m: float
    rotation_error_rad: float
    iterations: int
    reason: str = ""


def pose_error_vector(T: np.ndarray, T_target: np.ndarray) -> np.ndarray:
    """6-vector [Δp, Δω] (base-aligned) that moves ``T`` to ``T_target``."""
    dp = T_target[:3, 3] - T[:3, 3]
    dw = Rotation.from_matrix(T_target[:3, :3] @ T[:3, :3].T).as_rotvec()
    return np.concatenate([dp, dw])


class IKSolver:
    """Damped-least-squares IK with joint limits for one arm model (nominal kinematics)."""

    def __init__(self, model: str = "ur5e", lower: np.ndarray | None = None, upper: np.ndarray | None = None,
                 max_joint_step: float = 2.0):
        self.kin = Kinematics(model)
        self.lower = np.full(6, -2 * np.pi) if lower is None else np.asarray(lower, float)
        self.upper = np.full(6, 2 * np.pi) if upper is None else np.asarray(upper, float)
        self.max_joint_step = float(max_joint_step)

    def fk(self, q: np.ndarray) -> np.ndarray:
        return self.kin.fk(q)

    def _dls(self, T_target: np.ndarray, seed: np.ndarray, max_iter: int, tol_pos: float,
             tol_rot: float) -> tuple[np.ndarray, float, float, int]:
        q = np.clip(np.asarray(seed, float).copy(), self.lower, self.upper)
        ep = er = np.inf
        it = 0
        for it in range(1, max_iter + 1):  # noqa: B007 - the count is returned
            e = pose_error_vector(self.kin.fk(q), T_target)
            ep, er = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
            if ep < tol_pos and er < tol_rot:
                break
            J = self.kin.jacobian(q)
            lam2 = min(1e-2, 1e-4 + 0.1 * (ep + 0.1 * er)) ** 2
            dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(6), e)
            step = np.abs(dq).max()
            if step > 0.3:  # keep each iteration local so the solver stays on the seed's branch
                dq *= 0.3 / step
            q = np.clip(q + dq, self.lower, self.upper)
        return q, ep, er, it

    def _branch_problem(self, q: np.ndarray, seed: np.ndarray) -> str:
        if abs(np.sin(q[4])) < np.sin(WRIST_SINGULAR_RAD):
            return f"wrist singularity (wrist 2 at {np.degrees(q[4]):.1f}°)"
        if np.sign(np.sin(q[4])) != np.sign(np.sin(seed[4])):
            return "wrist flip (wrist 2 changes sign)"
        if np.sign(np.sin(q[2])) != np.sign(np.sin(seed[2])) and abs(np.sin(seed[2])) > 0.05:
            return "elbow flip (elbow changes sign)"
        jump = np.abs(q - seed)
        if jump.max() > self.max_joint_step:
            j = int(np.argmax(jump))
            return f"joint {j + 1} would jump {np.degrees(jump[j]):.0f}° from the previous view (branch change)"
        return ""

    def solve(self, base_T_tcp: np.ndarray, seed: np.ndarray, *, max_iter: int = 100,
              tol_pos: float = 1e-9, tol_rot: float = 1e-8, continuation_steps: int = 8) -> IKResult:
        """Joints that put the flange at ``base_T_tcp`` (4×4), near ``seed`` (6,). Never raises for
        an unreachable pose: returns ``ok=False`` with the reason."""
        seed = np.asarray(seed, float)
        q, ep, er, it = self._dls(base_T_tcp, seed, max_iter, tol_pos, tol_rot)
        problem = self._branch_problem(q, seed) if (ep < tol_pos * 10 and er < tol_rot * 10) else "no solution"
        total = it
        if problem:
            # continuation: walk the pose from the seed's to the target, solving from the last answer
            T0 = self.kin.fk(seed)
            slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T0[:3, :3], base_T_tcp[:3, :3]])))
            qc = seed.copy()
            for s in np.linspace(0.0, 1.0, continuation_steps + 1)[1:]:
                Ts = np.eye(4)
                Ts[:3, :3] = slerp([s]).as_matrix()[0]
                Ts[:3, 3] = (1 - s) * T0[:3, 3] + s * base_T_tcp[:3, 3]
                qc, ep, er, it = self._dls(Ts, qc, max_iter, tol_pos, tol_rot)
                total += it
            q = qc
            converged = ep < tol_pos * 10 and er < tol_rot * 10
            problem = self._branch_problem(q, seed) if converged else ""
            if not converged:
                at_limit = np.isclose(q, self.lower, atol=1e-6) | np.isclose(q, self.upper, atol=1e-6)
                if at_limit.any():
                    problem = (f"out of reach within the joint limits (joint {int(np.argmax(at_limit)) + 1} at "
                               f"its limit; {ep * 1000:.1f} mm short)")
                else:
                    problem = f"out of reach ({ep * 1000:.1f} mm, {np.degrees(er):.2f}° short)"
        return IKResult(not problem, q, ep, er, total, problem)


# ---------------------------------------------------------------------------------------------
# vectorised forward kinematics for safety checks


def batch_fk(q: np.ndarray, dh: DH | str = "ur5e", *, with_joints: bool = False):
    """``base_T_tool0`` for every row of ``q`` (T, 6) rad → (T, 4, 4); with ``with_joints`` also the
    origins of DH frames 1..5 (T, 5, 3) (elbow and wrist points, for table clearance)."""
    dh = MODELS[dh] if isinstance(dh, str) else dh
    q = np.atleast_2d(np.asarray(q, float))
    n = len(q)
    T = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    joints = []
    for i in range(6):
        th = q[:, i] + dh.offset[i]
        ct, st = np.cos(th), np.sin(th)
        ca, sa = np.cos(dh.alpha[i]), np.sin(dh.alpha[i])
        A = np.zeros((n, 4, 4))
        A[:, 0, 0], A[:, 0, 1], A[:, 0, 2], A[:, 0, 3] = ct, -st * ca, st * sa, dh.a[i] * ct
        A[:, 1, 0], A[:, 1, 1], A[:, 1, 2], A[:, 1, 3] = st, ct * ca, -ct * sa, dh.a[i] * st
        A[:, 2, 1], A[:, 2, 2], A[:, 2, 3] = sa, ca, dh.d[i]
        A[:, 3, 3] = 1.0
        T = T @ A
        if i < 5:
            joints.append(T[:, :3, 3].copy())
    if with_joints:
        return T, np.stack(joints, axis=1)
    return T
