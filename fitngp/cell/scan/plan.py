"""The scan plan: viewpoints → order → IK waypoints → ruckig segments → safety checks.

``plan_scan(config, start_q)`` is deterministic in the config: the IK chain always starts from
``arm.home`` and follows the same view order, so the joint goal of every view is the same in a
fresh scan and in a resumed one; only the first segment (from wherever the arm actually is)
differs. That is what lets a resumed scan end with the same dataset as an uninterrupted one.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from fitngp.cell.scan.ik import IKSolver
from fitngp.cell.scan.safety import UnsafePlan, Workspace, check_clearance, check_limits, check_start
from fitngp.cell.scan.trajectory import motion_limits, rest_to_rest
from fitngp.cell.scan.viewpoints import Viewpoint, select_viewpoints
from fitngp.drivers.base import JointTrajectory, MotionLimits
from fitngp.errors import JobFailed
from fitngp.geometry import from_xyz_quat, invert


class NotEnoughViews(JobFailed):
    """Fewer reachable, safe views than ``scan.min_views``; the message lists why each was skipped."""


@dataclass(frozen=True)
class SkippedView:
    """A viewpoint left out of the scan, with the reason (for the operator)."""

    index: int
    reason: str


@dataclass(frozen=True)
class Waypoint:
    """A reachable view: its joints and the nominal poses they give."""

    view: Viewpoint
    q: np.ndarray
    base_T_tcp: np.ndarray
    base_T_cam: np.ndarray


@dataclass(frozen=True)
class PlannedMove:
    """Move to one view: ``trajectory`` ends with the settle time at rest on ``waypoint.q``."""

    waypoint: Waypoint
    trajectory: JointTrajectory
    move_s: float
    settle_s: float

    @property
    def view_index(self) -> int:
        return self.waypoint.view.index


@dataclass
class ScanPlan:
    """A checked scan: the moves in order, the views skipped and why, and the timing budget.

    ``waypoints`` are ALL reachable views in scan order (captured or not): :meth:`replan` builds
    the moves again from another start or without some views, with the same joint goals.
    """

    moves: list[PlannedMove]
    skipped: list[SkippedView]
    start_q: np.ndarray
    tcp_T_cam: np.ndarray
    limits: MotionLimits
    dt: float
    settle_s: float
    capture_s: float
    workspace: Workspace
    waypoints: list[Waypoint]
    model: str = "ur5e"
    min_views: int = 1
    n_selected: int = 0
    planning_s: float = 0.0
    already_captured: list[int] = field(default_factory=list)

    @property
    def views(self) -> list[int]:
        """View indices this plan visits, in order (the pipeline counts them)."""
        return self.view_indices

    def replan(self, start_q: np.ndarray, skip_views: Iterable[int] = ()) -> ScanPlan:
        """The same scan from ``start_q`` (the arm's actual joints) without ``skip_views``; checked."""
        t0 = time.perf_counter()
        done = set(int(i) for i in skip_views) | set(self.already_captured)
        start_q = np.asarray(start_q, float)
        skipped = [v for v in self.skipped if not v.reason.startswith("unsafe path")]
        moves = _build_moves(self.waypoints, done, start_q, self.limits, self.dt, self.settle_s, self.tcp_T_cam,
                             self.workspace, self.model, skipped)
        plan = ScanPlan(moves, skipped, start_q, self.tcp_T_cam, self.limits, self.dt, self.settle_s,
                        self.capture_s, self.workspace, self.waypoints, self.model, min_views=self.min_views,
                        n_selected=self.n_selected, already_captured=sorted(done))
        _require_views(plan)
        check_plan(plan, start_q)
        plan.planning_s = time.perf_counter() - t0
        return plan

    @property
    def view_indices(self) -> list[int]:
        return [m.view_index for m in self.moves]

    def __len__(self) -> int:
        return len(self.moves)

    @property
    def motion_s(self) -> float:
        return float(sum(m.move_s for m in self.moves))

    @property
    def settle_total_s(self) -> float:
        return float(sum(m.settle_s for m in self.moves))

    @property
    def arm_time_s(self) -> float:
        """Trajectories + settle + capture: the scan's time at the arm."""
        return self.motion_s + self.settle_total_s + self.capture_s * len(self.moves)

    def summary(self) -> str:
        s = (f"{len(self.moves)} views, {self.arm_time_s:.1f} s at the arm ({self.motion_s:.1f} s moving, "
             f"{self.settle_total_s:.1f} s settling, {self.capture_s * len(self.moves):.1f} s capturing)")
        if self.skipped:
            s += f"; skipped {len(self.skipped)}: " + "; ".join(f"view {v.index}: {v.reason}" for v in self.skipped)
        return s


def control_period(config) -> float:
    """The trajectory sample period: the simulated arm's step, or the real controller's period."""
    if config.arm.driver == "sim":
        return float(config.sim.step_time_s)
    return 1.0 / float(config.arm.frequency_hz)


def nominal_tcp_T_cam(config) -> np.ndarray:
    """The hand-eye the cell believes: the calibrated one (``camera.hand_eye_file``; by default the
    cell's current calibration, written by ``fitngp calibrate``) when there is one, else the
    nominal mount ``camera.tcp_T_cam``."""
    from fitngp.cell.hand_eye import hand_eye_in_use

    used = hand_eye_in_use(config)  # 'current': the last saved calibration (fitngp.cell.hand_eye)
    if used.path is not None:
        from fitngp.calibration.store import load_hand_eye

        return np.asarray(load_hand_eye(used.path).tcp_T_cam, float)
    return from_xyz_quat(config.camera.tcp_T_cam)


def order_views(views: list[Viewpoint], start_position: np.ndarray | None = None) -> list[Viewpoint]:
    """Ring by ring from the highest ring down, serpentine: each ring starts at the view nearest the
    previous one and runs in the direction that makes the shorter camera path (on a full ring, any
    rotation of the circle)."""
    rings: dict[int, list[Viewpoint]] = {}
    for v in views:
        rings.setdefault(v.ring, []).append(v)
    order: list[Viewpoint] = []
    prev = None if start_position is None else np.asarray(start_position, float)
    for ring in sorted(rings, key=lambda r: -rings[r][0].elevation_deg):
        vs = sorted(rings[ring], key=lambda v: v.azimuth_deg)
        n = len(vs)
        pos = np.array([v.position for v in vs])
        steps = np.linalg.norm(pos - np.roll(pos, -1, axis=0), axis=1)  # i → i+1 (cyclic)
        full = n > 2 and steps.max() < 2.0 * np.median(steps) + 1e-9
        candidates = []
        starts = range(n) if full else (0, n - 1)
        for s in starts:
            for direction in (1, -1):
                idx = [(s + direction * k) % n for k in range(n)]
                if not full and idx != list(range(n)) and idx != list(range(n - 1, -1, -1)):
                    continue
                path = float(np.sum(np.linalg.norm(np.diff(pos[idx], axis=0), axis=1))) if n > 1 else 0.0
                entry = 0.0 if prev is None else float(np.linalg.norm(pos[idx[0]] - prev))
                candidates.append((entry + path, idx))
        _, best = min(candidates, key=lambda c: c[0])
        order += [vs[i] for i in best]
        prev = pos[best[-1]]
    return order


def solve_waypoints(views: list[Viewpoint], ik: IKSolver, tcp_T_cam: np.ndarray, seed: np.ndarray,
                    workspace: Workspace, model: str = "ur5e") -> tuple[list[Waypoint], list[SkippedView]]:
    """IK for each view in order, seeded from the previous solution; unreachable or unsafe views are
    skipped with the reason (the chain continues from the last good solution)."""
    cam_T_tcp = invert(tcp_T_cam)
    waypoints: list[Waypoint] = []
    skipped: list[SkippedView] = []
    q_prev = np.asarray(seed, float)
    for v in views:
        target = v.base_T_cam @ cam_T_tcp
        r = ik.solve(target, q_prev)
        if not r.ok:
            skipped.append(SkippedView(v.index, r.reason))
            continue
        try:
            check_clearance(r.q[None], tcp_T_cam, workspace, "pose", model)
        except UnsafePlan as e:
            skipped.append(SkippedView(v.index, f"unsafe: {_reason(e)}"))
            continue
        base_T_tcp = ik.fk(r.q)
        waypoints.append(Waypoint(v, r.q, base_T_tcp, base_T_tcp @ tcp_T_cam))
        q_prev = r.q
    return waypoints, skipped


def plan_scan(config, start_q: np.ndarray, *, skip_views: Iterable[int] = (), dt: float | None = None,
              views: list[Viewpoint] | None = None, tcp_T_cam: np.ndarray | None = None) -> ScanPlan:
    """Plan and check the scan of ``config`` (a :class:`fitngp.config.Config`) from the arm's actual
    joints ``start_q`` (6,), leaving out ``skip_views`` (view indices already captured).

    Raises :class:`NotEnoughViews` when fewer than ``scan.min_views`` views are reachable, and
    :class:`UnsafePlan` when a segment fails a safety check. Nothing moves.
    """
    t0 = time.perf_counter()
    scan, arm, cell = config.scan, config.arm, config.cell
    dt = control_period(config) if dt is None else float(dt)
    tcp_T_cam = nominal_tcp_T_cam(config) if tcp_T_cam is None else np.asarray(tcp_T_cam, float)
    limits = motion_limits(arm)
    workspace = Workspace.from_cell(cell)
    ik = IKSolver(arm.model, limits.lower, limits.upper, max_joint_step=scan.ik_max_joint_step_rad)
    home = np.asarray(arm.home, float)
    views = select_viewpoints(scan) if views is None else list(views)
    if not views:
        raise NotEnoughViews("the scan config selects no viewpoints (check views, coverage_deg, views_per_ring)")
    home_cam = (ik.fk(home) @ tcp_T_cam)[:3, 3]
    ordered = order_views(views, home_cam)
    waypoints, skipped = solve_waypoints(ordered, ik, tcp_T_cam, home, workspace, arm.model)
    done = set(int(i) for i in skip_views)
    start_q = np.asarray(start_q, float)
    moves = _build_moves(waypoints, done, start_q, limits, dt, scan.settle_s, tcp_T_cam, workspace, arm.model,
                         skipped)
    plan = ScanPlan(moves, skipped, start_q, tcp_T_cam, limits, dt, scan.settle_s, scan.capture_s, workspace,
                    waypoints, arm.model, min_views=scan.min_views, n_selected=len(views),
                    already_captured=sorted(done))
    _require_views(plan)
    check_plan(plan, start_q)
    plan.planning_s = time.perf_counter() - t0
    return plan


def _require_views(plan: ScanPlan) -> None:
    ok = len(plan.moves) + len(set(plan.already_captured) & {w.view.index for w in plan.waypoints})
    if ok < plan.min_views:
        skipped = plan.skipped
        reasons = "; ".join(f"view {s.index}: {s.reason}" for s in skipped[:12])
        more = f" (and {len(skipped) - 12} more)" if len(skipped) > 12 else ""
        raise NotEnoughViews(f"only {ok} of {plan.n_selected} views are reachable and safe, fewer than "
                             f"scan.min_views = {plan.min_views}; skipped {reasons}{more}. Bring the scan closer "
                             f"to the arm (scan.centre, scan.radius) or raise the lowest ring (scan.elevations_deg)")


def _build_moves(waypoints: list[Waypoint], done: set[int], start_q: np.ndarray, limits: MotionLimits,
                 dt: float, settle_s: float, tcp_T_cam: np.ndarray, workspace: Workspace, model: str,
                 skipped: list[SkippedView]) -> list[PlannedMove]:
    """Segments through the waypoints not in ``done``; a view whose segment would take the arm out of
    the safe volume is skipped (appended to ``skipped`` with the reason) and the next one tried."""
    moves: list[PlannedMove] = []
    q_prev = start_q
    n_settle = int(round(settle_s / dt))
    for wp in waypoints:
        if wp.view.index in done:
            continue
        traj = rest_to_rest(q_prev, wp.q, limits, dt, dwell_s=settle_s)
        try:
            check_clearance(traj.q, tcp_T_cam, workspace, "path", model)
        except UnsafePlan as e:
            skipped.append(SkippedView(wp.view.index, f"unsafe path: {_reason(e)}"))
            continue
        moves.append(PlannedMove(wp, traj, (len(traj.q) - 1 - n_settle) * dt, n_settle * dt))
        q_prev = wp.q
    return moves


def _reason(e: Exception) -> str:
    """The core of an UnsafePlan message (without the label and the hint)."""
    return str(e).split(" — ")[0].split(": ", 2)[-1]


def check_plan(plan: ScanPlan, actual_q: np.ndarray) -> None:
    """Every safety check on every sample of ``plan``; raises UnsafePlan / StartMismatch."""
    check_start(plan.start_q, actual_q)
    q_prev = plan.start_q
    for k, m in enumerate(plan.moves):
        label = f"move {k} to view {m.view_index}"
        if np.abs(m.trajectory.q[0] - q_prev).max() > 1e-9:
            raise UnsafePlan(f"{label}: does not start where the previous move ended")
        check_limits(m.trajectory, plan.limits, label)
        check_clearance(m.trajectory.q, plan.tcp_T_cam, plan.workspace, label, plan.model)
        q_prev = m.trajectory.q[-1]
