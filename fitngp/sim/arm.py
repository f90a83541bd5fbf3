"""The simulated UR5e: executes joint trajectories in simulated time over a :class:`SimWorld`.

It behaves as the project's real arm driver does, so the cell's code path is the same:

- ``execute`` checks the trajectory BEFORE anything moves (joint limits, speed, acceleration and
  jerk against ``ArmConfig``, no jump between samples, a start within 0.01 rad of the arm) and
  raises :class:`LimitViolation` with nothing moved; then it steps ``world.q`` sample by sample,
  advancing ``world.time`` by the sample period (sleeping to real time when ``sim.realtime``).
- ``stop()`` from any thread halts the arm within one control period: the loop checks a
  ``threading.Event`` under the world lock before every sample and raises ``ArmFault("stopped")``.
- ``joint_state()`` reports ``world.joint_reading()`` (encoder noise) stamped with the simulated
  time; ``tcp_pose()`` is NOMINAL FK of that reading, as a controller reports it (the physical
  flange, ``world.true_base_T_tcp()``, differs by the encoder offsets).
- Injected faults (``sim.faults``), each once, at the move to scan view ``k`` (the view the scan
  announced, ``world.view_index``; outside a scan, the k-th ``execute()`` call since creation,
  0-based): ``protective_stop_at_view`` stops midway and
  raises :class:`ProtectiveStop`, and the arm refuses to move until the operator clears it on the
  pendant (``world.clear_protective_stop()``, the same as :meth:`clear_protective_stop`; the cell's
  software never calls it);
  ``disconnect_at_view`` drops the connection midway (:class:`ArmDisconnected`, ``connect()``
  reconnects); ``stall_at_view`` freezes the state stream midway: the timestamps stop, the
  staleness watchdog stops the arm after ``arm.stale_after_s`` and :class:`StaleState` is raised
  until ``connect()``.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from fitngp.drivers.base import (
    ArmDisconnected,
    ArmFault,
    ArmStatus,
    JointState,
    JointTrajectory,
    LimitViolation,
    ProtectiveStop,
    StaleState,
)

START_TOLERANCE_RAD = 0.01
_SLACK = 1e-6  # relative: floating-point noise of a sampled profile


class SimArm:
    """A simulated UR5e on a :class:`fitngp.sim.world.SimWorld` (implements ``drivers.base.Arm``)."""

    def __init__(self, world):
        self.world = world
        self.config = world.arm
        self.faults = world.sim.faults
        self._connected = False
        self._stop = threading.Event()
        self._moving = False
        self._protective = False
        self._stalled = False
        self._frozen: JointState | None = None
        self._qd = np.zeros(6)
        self._executes = 0
        self._fired: set[str] = set()
        self.stop_requested_at: float | None = None  # simulated time of the last stop() during a move
        self.halted_at: float | None = None  # simulated time the arm stood still after it
        # the pendant belongs to the simulated world: ``world.clear_protective_stop()`` is the
        # operator's action (tests and demos call it; the cell never does)
        world.clear_protective_stop = self.clear_protective_stop

    # --- lifecycle -----------------------------------------------------------------------------

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        """Connects (or reconnects after a drop or a stall) at once. Never blocks."""
        with self.world.lock:
            self._connected = True
            self._stalled = False
            self._frozen = None

    def close(self) -> None:
        """Stops any motion and disconnects. Safe to call twice."""
        self.stop()
        with self.world.lock:
            self._connected = False

    def __enter__(self) -> SimArm:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- state ---------------------------------------------------------------------------------

    def _require_stream(self) -> None:
        if not self._connected:
            raise ArmDisconnected("the simulated arm is not connected")
        if self._stalled:
            raise StaleState(f"joint state timestamp frozen at {self._frozen.timestamp:.3f} s (simulated)"
                             if self._frozen else "joint state stopped updating")

    def joint_state(self) -> JointState:
        """The latest joint reading (with encoder noise) at the simulated time. Raises
        ArmDisconnected when not connected; after a stall it returns the frozen state until it is
        older than ``arm.stale_after_s`` (the watchdog), then raises StaleState."""
        with self.world.lock:
            if self._connected and self._stalled and self._frozen is not None:
                if self.world.time - self._frozen.timestamp <= self.config.stale_after_s:
                    return self._frozen
            self._require_stream()
            return JointState(self.world.joint_reading(), self._qd.copy(), float(self.world.time))

    def joint_positions(self) -> np.ndarray:
        return self.joint_state().q

    def tcp_pose(self) -> np.ndarray:
        """4×4 ``base_T_tcp``: NOMINAL FK of the joint reading (what a controller reports)."""
        return self.world.nominal_kin.fk(self.joint_state().q)

    def status(self) -> ArmStatus:
        if not self._connected or self._stalled:
            return ArmStatus.DISCONNECTED
        if self._protective:
            return ArmStatus.PROTECTIVE_STOP
        return ArmStatus.MOVING if self._moving else ArmStatus.OK

    # --- operator actions (the pendant) ----------------------------------------------------------

    def clear_protective_stop(self) -> None:
        """The operator unlocks the protective stop on the teach pendant. Simulates a person: the
        cell's software never calls this."""
        with self.world.lock:
            self._protective = False

    # --- motion --------------------------------------------------------------------------------

    def stop(self) -> None:
        """Halts the arm within one control period. Never blocks long, never raises, any thread."""
        with self.world.lock:
            if self._moving:
                self.stop_requested_at = float(self.world.time)
            self._stop.set()

    def check_trajectory(self, traj: JointTrajectory) -> None:
        """What the controller refuses before moving; raises LimitViolation."""
        cfg = self.config
        q, qd, qdd, dt = (np.asarray(traj.q, float), np.asarray(traj.qd, float), np.asarray(traj.qdd, float),
                          float(traj.dt))
        if q.ndim != 2 or q.shape[1] != 6 or len(q) < 1 or qd.shape != q.shape or qdd.shape != q.shape:
            raise LimitViolation(f"trajectory arrays must be (T, 6); got {q.shape}, {qd.shape}, {qdd.shape}")
        if not dt > 0 or not (np.isfinite(q).all() and np.isfinite(qd).all() and np.isfinite(qdd).all()):
            raise LimitViolation("trajectory holds non-finite values or a non-positive sample period")
        lo, hi = np.asarray(cfg.joint_lower), np.asarray(cfg.joint_upper)
        if (q < lo).any() or (q > hi).any():
            i, j = np.argwhere((q < lo) | (q > hi))[0]
            raise LimitViolation(f"sample {i}: joint {j + 1} at {q[i, j]:.4f} rad is outside [{lo[j]}, {hi[j]}]")
        checks = [("speed", np.abs(qd), cfg.max_velocity), ("acceleration", np.abs(qdd), cfg.max_acceleration)]
        if len(q) > 1:
            checks += [("speed between samples", np.abs(np.diff(q, axis=0)) / dt, cfg.max_velocity),
                       ("jerk", np.abs(np.diff(qdd, axis=0)) / dt, cfg.max_jerk)]
        for name, v, limit in checks:
            if (v > limit * (1 + _SLACK) + 1e-9).any():
                i, j = np.argwhere(v > limit * (1 + _SLACK) + 1e-9)[0]
                raise LimitViolation(f"sample {i}: joint {j + 1} {name} {v[i, j]:.4f} exceeds the limit {limit}")
        d = np.abs(q[0] - self.world.q)
        if d.max() > START_TOLERANCE_RAD:
            raise LimitViolation(f"the trajectory starts {np.degrees(d.max()):.2f}° from the arm's joints "
                                 f"(joint {int(np.argmax(d)) + 1}); allowed {np.degrees(START_TOLERANCE_RAD):.2f}°")

    def _fault_now(self, kind: str, count: int) -> bool:
        at = getattr(self.faults, f"{kind}_at_view")
        if at == count and kind not in self._fired:
            self._fired.add(kind)
            return True
        return False

    def execute(self, trajectory: JointTrajectory) -> None:
        """Blocks until the trajectory is done (in simulated time; real time with ``sim.realtime``).

        Raises LimitViolation (checked before anything moves), ProtectiveStop, ArmDisconnected,
        StaleState, or ArmFault("stopped") after stop().
        """
        world = self.world
        with world.lock:
            self._require_stream()
            if self._protective:
                raise ProtectiveStop("the arm is in a protective stop")
            self.check_trajectory(trajectory)
            count = self._executes if world.view_index is None else int(world.view_index)
            self._executes += 1
            self._stop.clear()
            self._moving = True
            self.stop_requested_at = self.halted_at = None
        q = np.asarray(trajectory.q, float)
        qd = np.asarray(trajectory.qd, float)
        dt = float(trajectory.dt)
        n = len(q)
        mid = n // 2
        fault = None
        for kind in ("protective_stop", "disconnect", "stall"):
            if self._fault_now(kind, count):
                fault = kind
                break
        stale_steps = max(1, int(np.ceil(self.config.stale_after_s / dt)))
        realtime = bool(world.sim.realtime)
        wall0 = time.monotonic()
        try:
            for i in range(n):
                with world.lock:
                    if self._stop.is_set():
                        self.halted_at = float(world.time)
                        self._qd = np.zeros(6)
                        raise ArmFault("stopped", hint="the arm was stopped; resume when ready")
                    if fault == "protective_stop" and i == mid:
                        self._protective = True
                        self._qd = np.zeros(6)
                        raise ProtectiveStop(f"protective stop during the move to view {count} (simulated)")
                    if fault == "disconnect" and i == mid:
                        self._connected = False
                        self._qd = np.zeros(6)
                        raise ArmDisconnected(f"connection lost during the move to view {count} (simulated)")
                    if fault == "stall" and i == mid:
                        self._frozen = JointState(world.joint_reading(), self._qd.copy(), float(world.time))
                        self._stalled = True
                    if fault == "stall" and i == mid + stale_steps:
                        self._qd = np.zeros(6)
                        raise StaleState(f"joint state frozen for {self.config.stale_after_s:.3f} s during the "
                                         f"move to view {count}; the watchdog stopped the arm (simulated)")
                    world.q = q[i].copy()
                    self._qd = qd[i].copy()
                    if i:
                        world.time += dt
                if realtime:
                    ahead = wall0 + i * dt - time.monotonic()
                    if ahead > 0:
                        time.sleep(ahead)
        finally:
            with world.lock:
                self._moving = False
                self._qd = np.zeros(6)
