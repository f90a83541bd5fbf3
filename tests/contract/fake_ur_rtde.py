"""A fake of ur_rtde 1.6.5 at its Python boundary: same constructor and method signatures
(checked against the installed module by tests/test_driver_ur.py), same failure behaviour.

What it copies from ur_rtde (rtde_control_interface.cpp, HARDWARE.md):
* range checks raise ``ValueError`` (std::range_error); servoJ's arguments are positional only;
* a command returns False on protective stop, e-stop, or when the control script is not running;
* ``sendCommand`` on a socket error reconnects and sends the SAME command again by itself;
* after a drop ``isConnected()`` is False and the getters keep returning the last values;
  after a stall ``isConnected()`` stays True and only ``getTimestamp()`` freezes;
* ``initPeriod()`` returns a ``datetime.timedelta``; ``waitPeriod(t)`` sleeps to t + step.

One :class:`FakeController` holds the state the three interfaces share and records every
command that reached "the controller" in ``log`` (name, args), so tests assert at the boundary.
The arm follows each servoJ setpoint at once.
"""

from __future__ import annotations

import datetime
import threading
import time

import numpy as np


class FakeController:
    def __init__(self, q0=(0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0), step_s: float = 0.002,
                 version=(5, 12, 0, 0)):
        self.lock = threading.RLock()
        self.q = np.array(q0, float)
        self.qd = np.zeros(6)
        self.tcp_pose = [0.4, 0.1, 0.3, 0.0, np.pi, 0.0]
        self.step_s = step_s
        self.version = version
        self.t0 = time.monotonic()
        self.frozen_ts: float | None = None
        self.connected = True
        self.protective = False
        self.estop = False
        self.safety_bits = 1  # normal mode
        self.robot_mode = 7
        self.program_running = True
        self.remote_control = True
        self.within_safety_limits = True
        self.accept_set_tcp = True
        self.drop_on_send: int | None = None  # the n-th servoJ hits a socket error (then ur_rtde replays it)
        self.reconnect_s = 0.3
        self.following = True  # False: the arm ignores setpoints (speed slider at 0, program paused)
        self.on_servo = None  # callback(count) after each servoJ reaches the controller
        self.servo_count = 0
        self.log: list[tuple[str, tuple]] = []
        self.unlock_calls = 0

    # --- what the test does to the "controller" ---------------------------------------------
    def timestamp(self) -> float:
        with self.lock:
            if self.frozen_ts is not None:
                return self.frozen_ts
            return round(time.monotonic() - self.t0, 3)

    def stall(self) -> None:
        with self.lock:
            self.frozen_ts = self.timestamp()

    def drop(self) -> None:
        with self.lock:
            self.frozen_ts = self.timestamp()
            self.connected = False

    def protective_stop(self) -> None:
        with self.lock:
            self.protective = True
            self.safety_bits = (1 << 2) | (1 << 10)
            self.program_running = False  # the control script stops with every safety stop
            self.qd[:] = 0

    def operator_clears_protective_stop(self) -> None:
        with self.lock:
            self.protective = False
            self.safety_bits = 1

    def motion_commands(self) -> list[tuple[str, tuple]]:
        return [c for c in self.log if c[0] in ("servoJ", "moveJ", "movePath", "speedJ", "moveL")]

    def record(self, name: str, *args) -> None:
        with self.lock:
            self.log.append((name, args))


def _within(value: float, lo: float, hi: float) -> None:
    if np.isnan(value):
        raise ValueError("The value is considered NaN")
    if not (lo <= value <= hi):
        raise ValueError(f"The value is not within [{lo};{hi}]")


class FakeRTDEReceiveInterface:
    def __init__(self, hostname: str, frequency: float = -1.0, variables: list[str] = [],  # noqa: B006
                 verbose: bool = False, use_upper_range_registers: bool = False, rt_priority: int = 0):
        self.c: FakeController = FAKES[hostname]
        self.variables = list(variables)

    def isConnected(self) -> bool:
        return self.c.connected

    def getTimestamp(self) -> float:
        return self.c.timestamp()

    def getActualQ(self) -> list[float]:
        with self.c.lock:
            return self.c.q.tolist()

    def getActualQd(self) -> list[float]:
        with self.c.lock:
            return self.c.qd.tolist()

    def getActualTCPPose(self) -> list[float]:
        return list(self.c.tcp_pose)

    def isProtectiveStopped(self) -> bool:
        return self.c.protective

    def isEmergencyStopped(self) -> bool:
        return self.c.estop

    def getSafetyStatusBits(self) -> int:
        return self.c.safety_bits

    def getSafetyMode(self) -> int:
        return 3 if self.c.protective else 1

    def getRobotMode(self) -> int:
        return self.c.robot_mode

    def disconnect(self) -> None:
        self.c.record("receive.disconnect")

    def reconnect(self) -> bool:
        return True


class FakeRTDEControlInterface:
    def __init__(self, hostname: str, frequency: float = -1.0, flags: int = 1, ur_cap_port: int = 50002,
                 rt_priority: int = 0):
        self.c: FakeController = FAKES[hostname]
        if not self.c.remote_control:
            raise RuntimeError("ur_rtde: Please enable remote control on the robot!")
        self.c.record("control.__init__", hostname, frequency)
        self.flags = flags

    # ur_rtde's sendCommand: refused on safety stop / script not running; replay after a drop
    def _send(self, name: str, *args) -> bool:
        c = self.c
        with c.lock:
            if c.protective or c.estop or not c.program_running:
                return False
        if name == "servoJ" and c.drop_on_send is not None and c.servo_count + 1 == c.drop_on_send:
            c.drop_on_send = None
            c.connected = False  # "Lost connection to robot..."
            time.sleep(c.reconnect_s)  # reconnect(): dashboard, script upload, RTDE setup
            c.connected = True
            c.frozen_ts = None
            c.record("control.reconnect")
            # ... and `return sendCommand(cmd)`: the same command again, on the new connection
        c.record(name, *args)
        return True

    def servoJ(self, q, speed, acceleration, time_, lookahead_time, gain, /) -> bool:  # positional only
        _within(speed, 0.0, 3.14)
        _within(acceleration, 0.0, 40.0)
        _within(lookahead_time, 0.03, 0.2)
        _within(gain, 100, 2000)
        ok = self._send("servoJ", list(q), speed, acceleration, time_, lookahead_time, gain)
        if ok:
            with self.c.lock:
                if self.c.following:
                    new = np.asarray(q, float)
                    self.c.qd = (new - self.c.q) / max(time_, 1e-9)
                    self.c.q = new
                self.c.servo_count += 1
                n = self.c.servo_count
            if self.c.on_servo is not None:
                self.c.on_servo(n)
        return ok

    def servoStop(self, a: float = 10.0) -> bool:
        self.c.record("servoStop", a)
        with self.c.lock:
            self.c.qd[:] = 0
        return True

    def stopJ(self, a: float = 2.0, asynchronous: bool = False) -> None:
        self.c.record("stopJ", a, asynchronous)

    def moveJ(self, q, speed: float = 1.05, acceleration: float = 1.4, asynchronous: bool = False) -> bool:
        _within(speed, 0.0, 3.14)
        _within(acceleration, 0.0, 40.0)
        return self._send("moveJ", list(q), speed, acceleration, asynchronous)

    def initPeriod(self) -> datetime.timedelta:
        return datetime.timedelta(seconds=time.monotonic())

    def waitPeriod(self, t_cycle_start: datetime.timedelta, /) -> None:
        remaining = t_cycle_start.total_seconds() + self.c.step_s - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)

    def getStepTime(self) -> float:
        return self.c.step_s

    def setTcp(self, tcp_offset: list[float], /) -> bool:
        self.c.record("setTcp", list(tcp_offset))
        return self.c.accept_set_tcp

    def setPayload(self, mass: float, cog: list[float], /) -> bool:
        self.c.record("setPayload", mass, list(cog))
        return True

    def isJointsWithinSafetyLimits(self, q: list[float], /) -> bool:
        self.c.record("isJointsWithinSafetyLimits", list(q))
        return self.c.within_safety_limits

    def isProgramRunning(self) -> bool:
        return self.c.program_running

    def reuploadScript(self) -> bool:
        self.c.record("reuploadScript")
        with self.c.lock:
            if self.c.protective or self.c.estop:
                return False
            self.c.program_running = True
        return True

    def isConnected(self) -> bool:
        return self.c.connected

    def stopScript(self) -> None:
        self.c.record("stopScript")
        self.c.program_running = False

    def disconnect(self) -> None:
        self.c.record("control.disconnect")

    def reconnect(self) -> bool:
        return True


class FakeDashboardClient:
    def __init__(self, hostname: str, port: int = 29999, verbose: bool = False):
        self.c: FakeController = FAKES[hostname]
        self.connected = False

    def connect(self, timeout_ms: int = 2000) -> None:
        self.connected = True

    def isConnected(self) -> bool:
        return self.connected

    def disconnect(self) -> None:
        self.connected = False

    def stop(self) -> None:
        self.c.record("dashboard.stop")

    def unlockProtectiveStop(self) -> None:
        self.c.unlock_calls += 1
        self.c.record("dashboard.unlockProtectiveStop")

    def closeSafetyPopup(self) -> None:
        self.c.record("dashboard.closeSafetyPopup")


FAKES: dict[str, FakeController] = {}
"""Fake controllers by host name (the constructors take only a host, like ur_rtde's)."""


def fake_sdk():
    from fitngp.drivers.ur import UrSdk

    return UrSdk(receive=lambda host, f, v: FakeRTDEReceiveInterface(host, f, v),
                 control=lambda host, f, flags: FakeRTDEControlInterface(host, f, flags),
                 dashboard=lambda host, port: FakeDashboardClient(host, port))


def fake_probe(version=(5, 12, 0, 0)):
    def probe(host: str, timeout: float, dashboard_port: int = 29999):
        if host not in FAKES:
            from fitngp.drivers.base import ArmDisconnected

            raise ArmDisconnected(f"no fake controller at {host}")
        return FAKES[host].version
    return probe


def fake_sdk_autocreate():
    """For a child process (fitngp.drivers.ur_process): a fake controller per host, made on first use."""
    from fitngp.drivers.ur import UrSdk

    def ensure(host: str) -> str:
        FAKES.setdefault(host, FakeController())
        return host

    return UrSdk(receive=lambda host, f, v: FakeRTDEReceiveInterface(ensure(host), f, v),
                 control=lambda host, f, flags: FakeRTDEControlInterface(ensure(host), f, flags),
                 dashboard=lambda host, port: FakeDashboardClient(ensure(host), port))
