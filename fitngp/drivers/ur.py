"""Universal Robots arm through ``ur_rtde`` (RTDE control + receive + dashboard).

Motion: servoJ streaming, not moveJ per waypoint
-------------------------------------------------
``execute()`` streams the planned trajectory to the controller with ``servoJ``, one sample per
controller step (``initPeriod()`` / ``servoJ(...)`` / ``waitPeriod(t)``; the plan is resampled to
the step time ``1 / frequency_hz`` when its own ``dt`` differs), then holds the goal until the
arm is within ``goal_tolerance_rad`` and ends with ``servoStop()``. Why:

* What runs is what was checked. The cell plans jerk-limited (ruckig) motion and the driver
  checks every sample against the joint, speed and acceleration limits. ``moveJ`` would replace
  that profile with the controller's own trapezoid between waypoints (and stop at each one
  unless blended), so the checked plan would not be the executed one.
* The host keeps control at every step. ``servoJ`` returns at once (ur_rtde does not wait for
  "done" on servo commands), so the loop checks the stop request, the safety bits and the
  receive watchdog every 2 ms. A blocking ``moveJ`` only returns at the end (or after ur_rtde's
  execution timeout), and ``stopJ`` only stops *asynchronous* moves.
* A replay is harmless by construction. ur_rtde's ``sendCommand`` catches a socket error,
  reconnects and calls itself again with the same command (``reconnect(); return
  sendCommand(cmd);`` in rtde_control_interface.cpp). Replaying one servoJ setpoint moves the arm
  at most one step along the checked path; replaying a moveJ would run a whole move behind the
  cell's back. :class:`NoReplayControl` additionally makes sure nothing more is sent after a
  drop (see there); tests/test_driver_ur_loopback.py shows both through real ur_rtde.
* A following-error watchdog stops a move whose arm is not near any recent setpoint.

Other facts this module relies on (HARDWARE.md): the constructors hold the GIL and never time
out, so :func:`fitngp.drivers.rtde_wire.probe_rtde` walks the RTDE handshake with timeouts
first; after a drop ``getActualQ()`` keeps returning the last values and after a stall only
``getTimestamp()`` freezes, so :class:`UrReceiver` keeps its own watchdog on the timestamp.
Protective stops are never unlocked from software: a move (or :meth:`UrArm.recover`) only
proceeds once the operator has cleared the stop on the pendant, then re-uploads the control script.

Poses: ur_rtde reports ``[x, y, z, rx, ry, rz]`` (m, axis-angle); this module converts to 4×4
``base_T_tcp`` and nowhere else. The vendor packages are imported only in :func:`ur_rtde_sdk`.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from fitngp.drivers.base import (
    ArmDisconnected,
    ArmFault,
    ArmPoweredOff,
    ArmStatus,
    EmergencyStop,
    JointState,
    JointTrajectory,
    LimitViolation,
    ProtectiveStop,
    RegistersInUse,
    RemoteControlRequired,
    StaleState,
)
from fitngp.drivers.config import ArmConfig
from fitngp.drivers.rtde_wire import RtdeProtocolError, probe_rtde
from fitngp.geometry import from_rotvec_pose

log = logging.getLogger(__name__)

RTDE_PORT = 30004  # fixed in ur_rtde's Python constructors
SCRIPT_PORT = 30003  # ur_rtde's ScriptClient uploads its control script here (seen on loopback)
ROBOT_MODE_RUNNING = 7
ROBOT_MODES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
               4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE"}

# getSafetyStatusBits(): bit 0 normal, 1 reduced, 2 protective stopped, 3 recovery, 4 safeguard
# stopped, 5 system e-stop, 6 robot e-stop, 7 e-stop, 8 violation, 9 fault, 10 stopped due to safety
SAFETY_PROTECTIVE = 1 << 2
SAFETY_SAFEGUARD = 1 << 4
SAFETY_EMERGENCY = (1 << 5) | (1 << 6) | (1 << 7)
SAFETY_VIOLATION_FAULT = (1 << 8) | (1 << 9) | (1 << 10)

RECEIVE_VARIABLES = ["timestamp", "actual_q", "actual_qd", "actual_TCP_pose", "robot_mode", "safety_mode",
                     "safety_status_bits", "runtime_state", "robot_status_bits"]
"""What the receive interface subscribes to: exactly what the getters used here read."""

# servoJ's speed and acceleration are "NOT used in current version" but range-checked
# (0..3.14 rad/s, 0..40 rad/s²) by ur_rtde: pass harmless values.
SERVO_UNUSED_SPEED = 0.5
SERVO_UNUSED_ACCELERATION = 0.5
SERVO_STOP_DECELERATION = 10.0  # ur_rtde's default for servoStop
SCRIPT_START_TIMEOUT_S = 5.0  # as ur_rtde's own waitForProgramRunning
# RTDEControlInterface's flags (rtde_control.RTDEControlInterface.FLAG_*; tests check these values)
FLAG_UPLOAD_SCRIPT = 1
FLAG_UPPER_RANGE_REGISTERS = 8
# A servoJ send normally takes well under a millisecond. ur_rtde's reconnect inside a send re-uploads
# and restarts the control script: hundreds of ms on the loopback controller (its program starts
# 0.2 s after the upload), seconds on a real one. 100 ms sits far from both, and far above what a
# loaded 2-core machine adds to a send (21 ms seen in CI).
MAX_SEND_S = 0.1


@dataclass(frozen=True)
class UrSdk:
    """How the driver builds ur_rtde's three interfaces. Tests pass fakes with the same signatures."""

    receive: Callable[[str, float, list[str]], Any]
    control: Callable[[str, float, int], Any]
    """(host, frequency, flags) → RTDEControlInterface"""
    dashboard: Callable[[str, int], Any]


def ur_rtde_sdk() -> UrSdk:
    """The real ur_rtde (imported here only, so nothing else loads it)."""
    try:
        import dashboard_client
        import rtde_control
        import rtde_receive
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ArmFault(f"ur_rtde is not installed ({e})", hint="pip install ur-rtde") from e
    return UrSdk(
        receive=lambda host, f, variables: rtde_receive.RTDEReceiveInterface(host, f, variables),
        control=lambda host, f, flags: rtde_control.RTDEControlInterface(host, f, flags),
        dashboard=lambda host, port: dashboard_client.DashboardClient(host, port),
    )


def probe_controller(host: str, timeout: float, dashboard_port: int = 29999) -> tuple[int, int, int, int]:
    """Check that the controller answers before ur_rtde's untimed, GIL-holding constructors run.

    Walks the RTDE receive handshake up to one data package (:func:`probe_rtde`) and opens the
    script and dashboard ports, each bounded by ``timeout``. Returns the controller version.
    Raises ArmDisconnected naming what did not answer, ArmPoweredOff for an arm that is not
    powered on with its brakes released (ur_rtde would wait 5 s for its script, then fail).
    """
    try:
        result = probe_rtde(host, RTDE_PORT, timeout, variables=("timestamp", "robot_mode"))
    except (OSError, RtdeProtocolError) as e:
        raise ArmDisconnected(f"the UR controller at {host} does not answer on RTDE port {RTDE_PORT}: {e}",
                              hint="check the address, the network cable and that the controller is booted") from e
    for port, what in ((SCRIPT_PORT, "script"), (dashboard_port, "dashboard")):
        try:
            socket.create_connection((host, port), timeout=timeout).close()
        except OSError as e:
            raise ArmDisconnected(f"the UR controller at {host} does not answer on its {what} port {port}: {e}",
                                  hint="is the robot in remote control mode, with the ports not blocked?") from e
    mode = int(result.sample.get("robot_mode", ROBOT_MODE_RUNNING))
    if mode != ROBOT_MODE_RUNNING:
        raise ArmPoweredOff(f"the UR arm at {host} is in robot mode {mode} ({ROBOT_MODES.get(mode, '?')}), "
                            "not RUNNING: no program can run on it")
    return result.controller_version


def control_setup_fault(host: str, e: BaseException, robot_mode: int | None) -> ArmFault:
    """ur_rtde's RTDEControlInterface constructor failed: name the controller setup that made it fail.

    * "Please enable remote control on the robot!": the pendant is in local mode (ur_rtde asks the
      dashboard, except for 127.0.0.1 and localhost);
    * "One of the RTDE input registers are already in use!": a fieldbus adapter holds them;
    * "Failed to start control script, before timeout of 5 seconds": the arm is powered off or its
      brakes are on (``robot_mode``), or a popup or another program keeps the script from starting.
    """
    msg = str(e)
    said = f"ur_rtde said: {msg.strip()}"
    if "remote control" in msg.lower():
        return RemoteControlRequired(f"the UR controller at {host} is in local mode ({said})")
    if "in use" in msg.lower():
        return RegistersInUse(f"the RTDE input registers of the UR controller at {host} are taken ({said})")
    if "failed to start control script" in msg.lower() or "not running" in msg.lower():
        if robot_mode is not None and robot_mode != ROBOT_MODE_RUNNING:
            return ArmPoweredOff(f"the UR arm at {host} is in robot mode {robot_mode} "
                                 f"({ROBOT_MODES.get(robot_mode, '?')}): ur_rtde's control script cannot start "
                                 f"({said})")
        return ArmFault(f"ur_rtde's control script did not start on {host} ({said})",
                        hint="look at the teach pendant: close any popup, clear a protective stop, stop any program "
                             "that is running, check it is in Remote Control; then connect again")
    return ArmFault(f"ur_rtde could not start its control script on {host}: {msg}",
                    hint="is the robot in remote control mode (pendant, top right) and powered on?")


def _call(what: str, fn: Callable, *args: Any) -> Any:
    """Call ur_rtde and turn its exceptions into the project's faults."""
    try:
        return fn(*args)
    except ValueError as e:  # ur_rtde's range checks (std::range_error / invalid_argument)
        raise LimitViolation(f"ur_rtde refused {what}: {e}") from e
    except RuntimeError as e:
        raise ArmDisconnected(f"ur_rtde failed in {what}: {e}") from e


class UrReceiver:
    """The read side: joint state, TCP pose, status, with a staleness watchdog on the timestamp.

    ``rcv`` is an ``RTDEReceiveInterface`` (or a fake with its signatures). Thread-safe: every
    getter only reads ur_rtde's cached state.
    """

    def __init__(self, rcv: Any, stale_after_s: float, clock: Callable[[], float] = time.monotonic):
        self.rcv = rcv
        self.stale_after_s = stale_after_s
        self._clock = clock
        self._lock = threading.Lock()
        self._last_ts: float | None = None
        self._last_change = clock()
        self.reason = ""
        """Why the last status was not OK, in words."""

    def check_fresh(self) -> float:
        """The controller timestamp, s; raises ArmDisconnected after a drop, StaleState when the
        timestamp has not advanced for ``stale_after_s``. Never blocks."""
        if not _call("isConnected", self.rcv.isConnected):
            raise ArmDisconnected("the RTDE receive connection is lost (isConnected() is False)")
        ts = float(_call("getTimestamp", self.rcv.getTimestamp))
        now = self._clock()
        with self._lock:
            if ts != self._last_ts:
                self._last_ts, self._last_change = ts, now
            elif now - self._last_change > self.stale_after_s:
                raise StaleState(f"the controller timestamp has been {ts:.3f} s for "
                                 f"{now - self._last_change:.3f} s (limit {self.stale_after_s:g} s)")
        return ts

    def wait_fresh(self, timeout: float) -> float:
        """Block until the timestamp advances once (a live stream), at most ``timeout``."""
        t0 = self._clock()
        first = float(_call("getTimestamp", self.rcv.getTimestamp))
        while True:
            ts = self.check_fresh()
            if ts != first:
                return ts
            if self._clock() - t0 > timeout:
                raise StaleState(f"the controller timestamp did not advance within {timeout:g} s")
            time.sleep(0.001)

    def joint_state(self) -> JointState:
        ts = self.check_fresh()
        q = np.asarray(_call("getActualQ", self.rcv.getActualQ), dtype=float)
        qd = np.asarray(_call("getActualQd", self.rcv.getActualQd), dtype=float)
        if q.shape != (6,) or qd.shape != (6,) or not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd))):
            raise ArmFault(f"the controller sent an invalid joint state q={q.tolist()}")
        return JointState(q=q, qd=qd, timestamp=ts)

    def tcp_pose(self) -> np.ndarray:
        """4×4 ``base_T_tcp`` from ``getActualTCPPose()`` ([x y z rx ry rz], m, axis-angle)."""
        self.check_fresh()
        p = np.asarray(_call("getActualTCPPose", self.rcv.getActualTCPPose), dtype=float)
        if p.shape != (6,) or not np.all(np.isfinite(p)):
            raise ArmFault(f"the controller sent an invalid TCP pose {p.tolist()}")
        return from_rotvec_pose(p)

    def raise_if_stopped(self) -> None:
        """Raise EmergencyStop / ProtectiveStop if the safety system holds the arm."""
        if _call("isEmergencyStopped", self.rcv.isEmergencyStopped):
            raise EmergencyStop("the emergency stop is pressed")
        bits = int(_call("getSafetyStatusBits", self.rcv.getSafetyStatusBits))
        if bits & SAFETY_EMERGENCY:
            raise EmergencyStop(f"the controller reports an emergency stop (safety bits {bits:#06x})")
        if _call("isProtectiveStopped", self.rcv.isProtectiveStopped) or bits & SAFETY_PROTECTIVE:
            raise ProtectiveStop("the controller raised a protective stop")
        if bits & SAFETY_SAFEGUARD:
            raise ProtectiveStop("safeguard stop: a safeguard input (door, light curtain) is open",
                                 hint="close the safeguard (and reset it if it is not auto-reset), then resume")
        if bits & SAFETY_VIOLATION_FAULT:
            raise ProtectiveStop(f"the safety system stopped the arm (violation or fault, safety bits {bits:#06x})",
                                 hint="read the log on the teach pendant, clear the fault there, then resume")

    def status(self, moving: bool = False) -> ArmStatus:
        """Status from the safety bits and the robot mode. Never raises."""
        try:
            self.check_fresh()
            try:
                self.raise_if_stopped()
            except EmergencyStop as e:
                self.reason = str(e)
                return ArmStatus.EMERGENCY_STOP
            except ProtectiveStop as e:
                self.reason = str(e)
                return ArmStatus.PROTECTIVE_STOP
            mode = int(self.rcv.getRobotMode())
            if mode != ROBOT_MODE_RUNNING:
                # ArmStatus has no "powered off"; the arm cannot move, say why in ``reason``
                self.reason = (f"robot mode {mode} ({ROBOT_MODES.get(mode, '?')}): "
                               "power the arm on and release the brakes from the pendant")
                return ArmStatus.DISCONNECTED
            self.reason = ""
            return ArmStatus.MOVING if moving else ArmStatus.OK
        except Exception as e:  # status never raises
            self.reason = str(e)
            return ArmStatus.DISCONNECTED


class NoReplayControl:
    """Wraps ``RTDEControlInterface`` so that ur_rtde's reconnect-and-resend can never replay a move.

    ur_rtde resends a command by itself after reconnecting inside the same call, and its receive
    thread reconnects in the background. This wrapper (1) never sends a motion command while
    ``isConnected()`` is False, (2) treats a send that took longer than ``max_send_s`` (servoJ
    normally returns in well under a millisecond; a reconnect uploads the script and takes
    hundreds) or that ends disconnected as a lost connection, and (3) latches that: once lost,
    nothing more is sent on this connection — only a fresh ``connect()`` (the operator's resume)
    clears it. Motion is only servoJ, so the one command ur_rtde may already have replayed is a
    setpoint one step along the checked path.
    """

    def __init__(self, ctrl: Any, max_send_s: float):
        self.ctrl = ctrl
        self.max_send_s = max_send_s
        self.lost = ""
        """Why the connection counts as lost (empty while usable)."""

    def _guarded(self, what: str, fn: Callable, *args: Any) -> Any:
        if self.lost:
            raise ArmDisconnected(f"not sending {what}: the connection was lost earlier ({self.lost})",
                                  hint="reconnect the arm (resume) after checking the network")
        if not self.ctrl.isConnected():
            self.lost = "isConnected() was False before a send"
            raise ArmDisconnected(f"not sending {what}: the RTDE control connection is down")
        t0 = time.monotonic()
        result = _call(what, fn, *args)
        took = time.monotonic() - t0
        if not self.ctrl.isConnected():
            self.lost = f"the connection dropped during {what}"
            raise ArmDisconnected(self.lost)
        if took > self.max_send_s:
            self.lost = f"{what} took {took * 1000:.0f} ms (limit {self.max_send_s * 1000:.0f}): ur_rtde reconnected"
            raise ArmDisconnected(self.lost)
        return result

    def query(self, what: str, fn: Callable, *args: Any) -> Any:
        """A non-motion command (a replay of it is harmless); still never on a down connection."""
        if self.lost:
            raise ArmDisconnected(f"not sending {what}: the connection was lost earlier ({self.lost})",
                                  hint="reconnect the arm (resume) after checking the network")
        if not self.ctrl.isConnected():
            self.lost = "isConnected() was False before a query"
            raise ArmDisconnected(f"not sending {what}: the RTDE control connection is down")
        return _call(what, fn, *args)

    def servo(self, q: list[float], step_s: float, lookahead_s: float, gain: float) -> bool:
        return bool(self._guarded("servoJ", self.ctrl.servoJ, q, SERVO_UNUSED_SPEED, SERVO_UNUSED_ACCELERATION,
                                  step_s, lookahead_s, gain))

    def servo_stop(self) -> None:
        """Stop servoing. Allowed even when latched lost, but never on a down connection (ur_rtde
        would block in its own reconnect): the controller holds the last setpoint meanwhile."""
        if self.ctrl.isConnected():
            try:
                self.ctrl.servoStop(SERVO_STOP_DECELERATION)
            except Exception as e:  # stopping must not raise
                log.warning("servoStop failed: %s", e)


class UrArm:
    """A UR arm (e-Series at 500 Hz or CB3 at 125 Hz) through ur_rtde. Implements ``Arm``.

    ``sdk`` builds ur_rtde's interfaces (:func:`ur_rtde_sdk` by default); tests pass fakes.
    ``probe`` checks the controller answers before those constructors run (they hold the GIL
    and never time out); tests pass one that accepts their fake host.
    """

    def __init__(self, cfg: ArmConfig, sdk: UrSdk | None = None,
                 probe: Callable[[str, float, int], tuple[int, int, int, int]] | None = probe_controller):
        cfg.check()
        self.cfg = cfg
        self._sdk = sdk
        self._probe = probe
        self.step_s = 1.0 / cfg.frequency_hz
        self._rcv: Any = None
        self._ctrl: Any = None
        self._dash: Any = None
        self.receiver: UrReceiver | None = None
        self.control: NoReplayControl | None = None
        self._cmd_lock = threading.Lock()  # one thread talks to the control interface at a time
        self._stop_requested = threading.Event()
        self._stop_acked = threading.Event()
        self._executing = threading.Event()
        self._stopped_by_safety = ""  # why the last move ended in a safety stop (until the script is back)
        self._lower = np.asarray(cfg.joint_lower, float)
        self._upper = np.asarray(cfg.joint_upper, float)

    # --- lifecycle --------------------------------------------------------------------------

    @property
    def is_connected(self) -> bool:
        try:
            return bool(self._rcv is not None and self._ctrl is not None and self._rcv.isConnected()
                        and self._ctrl.isConnected())
        except Exception:
            return False

    def __enter__(self) -> UrArm:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def connect(self) -> None:
        """Probe the controller (bounded by ``connect_timeout_s`` per step), build ur_rtde's
        receive, dashboard and control interfaces, set TCP and payload, and wait for fresh data.
        Blocks up to a few seconds (the control interface uploads its script). Raises
        ArmDisconnected / ArmFault; on failure everything opened is released."""
        if self.is_connected and self.control is not None and not self.control.lost:
            return
        self.close()
        cfg = self.cfg
        if self._probe is not None:
            version = self._probe(cfg.host, cfg.connect_timeout_s, cfg.dashboard_port)
            if version[0] < 5 and cfg.frequency_hz > 125:
                raise ArmFault(f"the controller is a CB3 (version {'.'.join(map(str, version))}), which runs "
                               f"RTDE at 125 Hz, but frequency_hz is {cfg.frequency_hz:g}",
                               hint="set arm.frequency_hz: 125 in the config")
        sdk = self._sdk or ur_rtde_sdk()
        try:
            self._rcv = _call("RTDEReceiveInterface", sdk.receive, cfg.host, cfg.frequency_hz, RECEIVE_VARIABLES)
            self.receiver = UrReceiver(self._rcv, cfg.stale_after_s)
            self.receiver.wait_fresh(max(cfg.connect_timeout_s, 5 * cfg.stale_after_s))
            self._dash = _call("DashboardClient", sdk.dashboard, cfg.host, cfg.dashboard_port)
            _call("DashboardClient.connect", self._dash.connect, int(cfg.connect_timeout_s * 1000))
            flags = FLAG_UPLOAD_SCRIPT | (FLAG_UPPER_RANGE_REGISTERS if cfg.upper_range_registers else 0)
            try:
                self._ctrl = sdk.control(cfg.host, cfg.frequency_hz, flags)
            except RuntimeError as e:
                try:
                    mode: int | None = int(self._rcv.getRobotMode())
                except Exception:
                    mode = None
                raise control_setup_fault(cfg.host, e, mode) from e
            # The step time is not asked of the controller: ur_rtde's getStepTime() reads an output
            # register that its script may not have written yet (a race); the probe's controller
            # version already refused 500 Hz on a CB3.
            self.control = NoReplayControl(self._ctrl, max_send_s=MAX_SEND_S)
            if not _call("setTcp", self._ctrl.setTcp, list(map(float, cfg.tcp_offset))):
                raise ArmFault("the controller refused setTcp", hint="is the control script running? check the pendant")
            if not _call("setPayload", self._ctrl.setPayload, float(cfg.payload_kg), list(map(float, cfg.payload_cog))):
                raise ArmFault("the controller refused setPayload",
                               hint="check the payload mass against the arm's rating")
        except BaseException:
            self.close()
            raise
        self._stopped_by_safety = ""

    def close(self) -> None:
        """Stop any motion, disconnect every interface. Safe to call twice; never raises."""
        self.stop()
        # a move in another thread ends within one step of stop(); never disconnect under it
        if not self._cmd_lock.acquire(timeout=2.0):
            log.error("close(): a move did not end within 2 s of stop(); leaving the interfaces open")
            return
        try:
            if self.control is not None:
                self.control.servo_stop()
            self._stop_script()
            for name in ("_ctrl", "_rcv", "_dash"):
                obj = getattr(self, name)
                setattr(self, name, None)
                if obj is not None:
                    try:
                        obj.disconnect()
                    except Exception as e:
                        log.warning("%s.disconnect failed: %s", name, e)
            self.control = None
            self.receiver = None
        finally:
            self._cmd_lock.release()

    def _stop_script(self) -> None:
        """End ur_rtde's control script on the controller, so no program of ours keeps running there
        after we leave. Only on a live connection (ur_rtde would block in its own reconnect)."""
        ctrl = self._ctrl
        try:
            if ctrl is not None and ctrl.isConnected():
                ctrl.stopScript()
        except Exception as e:
            log.warning("stopScript failed: %s", e)

    # --- state ------------------------------------------------------------------------------

    def _receiver(self) -> UrReceiver:
        if self.receiver is None:
            raise ArmDisconnected("the arm is not connected", hint="connect first")
        return self.receiver

    def joint_state(self) -> JointState:
        """The latest joint state; never blocks. Raises ArmDisconnected or StaleState."""
        return self._receiver().joint_state()

    def joint_positions(self) -> np.ndarray:
        return self.joint_state().q

    def tcp_pose(self) -> np.ndarray:
        """4×4 ``base_T_tcp`` with the TCP offset set from config; never blocks."""
        return self._receiver().tcp_pose()

    def status(self) -> ArmStatus:
        """OK / MOVING / PROTECTIVE_STOP / EMERGENCY_STOP / DISCONNECTED; never raises, never
        blocks. ``status_reason`` says why when not OK (powered-off arms report DISCONNECTED)."""
        if self.receiver is None:
            return ArmStatus.DISCONNECTED
        if self.control is not None and self.control.lost:
            self.receiver.reason = self.control.lost
            return ArmStatus.DISCONNECTED
        return self.receiver.status(moving=self._executing.is_set())

    @property
    def status_reason(self) -> str:
        return self.receiver.reason if self.receiver is not None else "not connected"

    # --- motion -----------------------------------------------------------------------------

    def check_trajectory(self, trajectory: JointTrajectory) -> np.ndarray:
        """Check the plan against the configured limits and resample it to the controller step.

        Returns (N, 6) joint setpoints, one per controller step. Raises LimitViolation before
        anything is sent: wrong shape, non-finite values, a joint outside its limits, a speed,
        acceleration or jerk (stated, or implied by the samples) above the limit.
        """
        cfg = self.cfg
        q = np.asarray(trajectory.q, float)
        qd = np.asarray(trajectory.qd, float)
        qdd = np.asarray(trajectory.qdd, float)
        dt = float(trajectory.dt)
        if q.ndim != 2 or q.shape[1] != 6 or len(q) < 1 or qd.shape != q.shape or qdd.shape != q.shape:
            raise LimitViolation(f"a trajectory needs q, qd, qdd of shape (T, 6); "
                                 f"got {q.shape}, {qd.shape}, {qdd.shape}")
        if not (dt > 0 and np.isfinite(dt)) or not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd))
                                                    and np.all(np.isfinite(qdd))):
            raise LimitViolation("the trajectory holds non-finite values or a non-positive dt")
        tol = 1e-6
        below = np.argwhere(q < self._lower - tol)
        above = np.argwhere(q > self._upper + tol)
        if len(below) or len(above):
            i, j = (below if len(below) else above)[0]
            raise LimitViolation(f"sample {i}: joint {j} at {q[i, j]:.4f} rad is outside "
                                 f"[{self._lower[j]:.4f}, {self._upper[j]:.4f}]")
        v_lim, a_lim = cfg.max_velocity, cfg.max_acceleration
        # 1 % slack for the planner's rounding; the implied speed also catches a plan whose
        # qd column does not match its positions
        v_implied = np.abs(np.diff(q, axis=0)) / dt if len(q) > 1 else np.zeros((0, 6))
        jerk = np.abs(np.diff(qdd, axis=0)) / dt if len(q) > 1 else np.zeros((0, 6))
        for name, arr, lim in (("speed", np.abs(qd), v_lim), ("speed between samples", v_implied, v_lim),
                               ("acceleration", np.abs(qdd), a_lim), ("jerk", jerk, cfg.max_jerk)):
            if arr.size and arr.max() > lim * 1.01:
                i, j = np.unravel_index(int(np.argmax(arr)), arr.shape)
                raise LimitViolation(f"sample {i}: joint {j} {name} {arr[i, j]:.3f} exceeds the limit {lim:g}")
        if abs(dt - self.step_s) < 1e-9 or len(q) == 1:
            return q
        t_src = np.arange(len(q)) * dt
        t_dst = np.arange(0.0, t_src[-1] + 1e-12, self.step_s)
        if t_dst[-1] < t_src[-1]:
            t_dst = np.append(t_dst, t_src[-1])
        return np.stack([np.interp(t_dst, t_src, q[:, j]) for j in range(6)], axis=1)

    def execute(self, trajectory: JointTrajectory) -> None:
        """Stream the trajectory with servoJ; block until the arm is at the goal.

        Everything is checked before the first command: limits (LimitViolation), the plan's start
        against the measured joints, the controller's own safety limits for the goal, the safety
        bits and the data's freshness. Raises ProtectiveStop / EmergencyStop (and again on every
        call until the operator has cleared it on the pendant; then the control script, which
        stops with it, is re-uploaded), ArmDisconnected / StaleState, or ArmFault when stopped by
        :meth:`stop` or when the goal is not reached within ``settle_timeout_s``.
        """
        setpoints = self.check_trajectory(trajectory)
        receiver = self._receiver()
        control = self.control
        if control is None or self._ctrl is None:
            raise ArmDisconnected("the arm is not connected", hint="connect first")
        if control.lost:
            raise ArmDisconnected(f"not moving: the connection was lost earlier ({control.lost})",
                                  hint="reconnect the arm (resume) after checking the network")
        # a safety stop still held: refuse, nothing is sent. Software never unlocks it; once the
        # operator has cleared it on the pendant, the resumed move re-uploads the control script
        # (it stops with every safety stop) below.
        receiver.raise_if_stopped()
        q_now = receiver.joint_state().q
        gap = np.abs(setpoints[0] - q_now)
        if gap.max() > self.cfg.start_tolerance_rad:
            j = int(np.argmax(gap))
            raise LimitViolation(f"the plan starts {gap[j]:.4f} rad from the measured joint {j} "
                                 f"(tolerance {self.cfg.start_tolerance_rad:g})",
                                 hint="re-plan from the arm's current joints")
        goal = setpoints[-1]
        with self._cmd_lock:
            self._ensure_script(control)
            if not control.query("isJointsWithinSafetyLimits", self._ctrl.isJointsWithinSafetyLimits, goal.tolist()):
                raise LimitViolation(f"the controller's safety limits refuse the goal {np.round(goal, 4).tolist()}",
                                     hint="re-plan within the safety configuration set on the pendant")
            self._stop_requested.clear()
            self._stop_acked.clear()
            self._executing.set()
            try:
                self._stream(setpoints, receiver, control)
            except ArmDisconnected as e:
                # latch it (StaleState too: after a drop ur_rtde's receive side may first look
                # stalled): its threads may reconnect by themselves a moment later, and status()
                # must still say DISCONNECTED, and nothing more be sent, until the operator's connect()
                control.lost = control.lost or f"the connection failed during a move ({e})"
                raise
            finally:
                self._executing.clear()
                control.servo_stop()
                self._stop_acked.set()

    def _ensure_script(self, control: NoReplayControl) -> None:
        """Re-upload ur_rtde's control script if it is not running: it stops with every safety
        stop (cleared by the operator: :meth:`UrReceiver.raise_if_stopped` passed), with a program
        stop from the pendant or the dashboard. Moves nothing. Call with ``_cmd_lock`` held."""
        if control.query("isProgramRunning", self._ctrl.isProgramRunning):
            return
        log.warning("the ur_rtde control script is not running (%s): re-uploading it",
                    self._stopped_by_safety or "stopped from the pendant or the dashboard?")
        uploaded = control.query("reuploadScript", self._ctrl.reuploadScript)
        deadline = time.monotonic() + SCRIPT_START_TIMEOUT_S  # the upload does not wait for the start
        while uploaded and not control.query("isProgramRunning", self._ctrl.isProgramRunning):
            if time.monotonic() > deadline:
                uploaded = False
            time.sleep(0.01)
        if not uploaded:
            raise ArmFault("the ur_rtde control script is not running and could not be re-uploaded",
                           hint="is the robot in remote control mode with no popup on the pendant? then resume")
        self._stopped_by_safety = ""

    def _stream(self, setpoints: np.ndarray, receiver: UrReceiver, control: NoReplayControl) -> None:
        cfg = self.cfg
        ctrl = self._ctrl
        goal = setpoints[-1]
        settle_deadline: float | None = None
        # following-error watchdog: servoJ tracks about one lookahead time behind; an arm that is
        # not near any setpoint of the last two lookahead times is not following (speed slider,
        # a paused or restarted program, a reconnect ur_rtde did by itself)
        window = 2 * max(1, int(round(cfg.servo_lookahead_s / self.step_s))) + 5
        i = 0
        while True:
            t_cycle = ctrl.initPeriod()
            if self._stop_requested.is_set():
                control.servo_stop()
                self._stop_acked.set()
                raise ArmFault("the move was stopped on request", hint="resume to continue the scan")
            try:
                receiver.raise_if_stopped()
            except (ProtectiveStop, EmergencyStop) as e:
                self._stopped_by_safety = str(e)
                raise
            k = min(i, len(setpoints) - 1)
            q_now = receiver.joint_state().q  # also the staleness check
            error = float(np.abs(setpoints[max(0, k - window):k + 1] - q_now).max(axis=1).min())
            if error > cfg.following_error_rad:
                raise ArmFault(f"the arm is not following the plan: {error:.3f} rad from every setpoint of the "
                               f"last {window * self.step_s:.2f} s (limit {cfg.following_error_rad:g})",
                               hint="check the speed slider on the pendant (100 %), the payload and the network, "
                                    "then resume")
            target = setpoints[k]
            if not control.servo(target.tolist(), self.step_s, cfg.servo_lookahead_s, cfg.servo_gain):
                self._raise_refused(receiver)
            if i >= len(setpoints) - 1:  # holding the goal: done when the arm is there and still
                now = time.monotonic()
                settle_deadline = settle_deadline or now + cfg.settle_timeout_s
                state = receiver.joint_state()
                if np.abs(state.q - goal).max() <= cfg.goal_tolerance_rad and np.abs(state.qd).max() < 0.01:
                    return
                if now > settle_deadline:
                    raise ArmFault(f"the arm did not reach the goal within {cfg.settle_timeout_s:g} s "
                                   f"(off by {np.abs(state.q - goal).max():.4f} rad)",
                                   hint="check the payload and the speed slider on the pendant (must be 100 %)")
            i += 1
            ctrl.waitPeriod(t_cycle)

    def _raise_refused(self, receiver: UrReceiver) -> None:
        """servoJ returned False: say why (ur_rtde returns False on protective stop, e-stop,
        'control script not running' or timeout)."""
        try:
            receiver.raise_if_stopped()
        except (ProtectiveStop, EmergencyStop) as e:
            self._stopped_by_safety = str(e)
            raise
        running = False
        try:
            running = bool(self._ctrl.isProgramRunning())
        except Exception:
            pass
        if not running:
            raise ArmFault("the controller refused the move: the ur_rtde control script is not running",
                           hint="check the pendant (a popup, local mode?), then recover() and resume")
        raise ArmFault("the controller refused the move (servoJ returned False)")

    def stop(self) -> None:
        """Stop the arm at once; callable from any thread; never raises; returns within ~50 ms.

        While a move streams, the streaming loop sees the request within one controller step and
        sends servoStop itself (ur_rtde is not safe for two threads sending commands). If it does
        not acknowledge within 50 ms (stuck in a vendor call), the dashboard server is told to
        stop the program, from a helper thread so this call never blocks on the network.
        """
        try:
            self._stop_requested.set()
            if self._executing.is_set() and not self._stop_acked.wait(timeout=0.05):
                threading.Thread(target=self._dashboard_stop, daemon=True, name="ur-dashboard-stop").start()
        except Exception as e:  # stop never raises
            log.error("stop failed: %s", e)

    def _dashboard_stop(self) -> None:
        dash = self._dash
        if dash is None:
            return
        try:
            dash.stop()
            log.warning("stopped the program through the dashboard: the control script must be re-uploaded")
        except Exception as e:
            log.error("dashboard stop failed: %s", e)

    def recover(self) -> None:
        """Get ready to move after a safety stop that the OPERATOR has cleared on the pendant
        (``execute()`` does the same by itself). Never unlocks the stop from software: raises
        ProtectiveStop / EmergencyStop while the controller still reports one; otherwise
        re-uploads ur_rtde's control script if it stopped. Blocks up to a few seconds."""
        receiver = self._receiver()
        if self.control is None or self._ctrl is None:
            raise ArmDisconnected("the arm is not connected", hint="connect first")
        receiver.raise_if_stopped()
        with self._cmd_lock:
            self._ensure_script(self.control)
