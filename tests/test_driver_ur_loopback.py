"""ur_rtde itself against a small UR controller in another process (it must be another process:
ur_rtde's constructors hold the GIL).

Receive side: the server (fitngp.drivers.rtde_wire, `python -m fitngp.drivers.rtde_wire`) speaks
the public RTDE protocol (protocol version, controller version, output setup, start/pause, data
packages), and the driver's read side (UrReceiver: joint state, TCP pose, status from the safety
bits and robot mode, staleness watchdog) runs on what ur_rtde's RTDEReceiveInterface reads.

Control side (`--control`, UrControllerServer): the server also plays the dashboard, the script
port and the command handshake of ur_rtde's control script, so the WHOLE UrArm — its timed probe,
real RTDEReceiveInterface, DashboardClient and RTDEControlInterface — connects, sets TCP and
payload and streams servoJ; and a connection dropped mid-stream shows ur_rtde's own
reconnect-and-resend, which the driver must catch without sending anything more.

Guards against hanging: the driver's own timed probe walks the RTDE handshake first, and a
faulthandler watchdog ends the run if an untimed ur_rtde constructor ever blocks anyway.
"""

from __future__ import annotations

import faulthandler
import json
import os
import queue
import subprocess
import sys
import threading
import time
import warnings

import numpy as np
import pytest
import rtde_receive

from fitngp.drivers.base import (
    ArmDisconnected,
    ArmFault,
    ArmPoweredOff,
    ArmStatus,
    RegistersInUse,
    RemoteControlRequired,
    StaleState,
)
from fitngp.drivers.rtde_wire import probe_rtde
from fitngp.drivers.ur import RECEIVE_VARIABLES, UrReceiver

# a loopback address of our own (all of 127/8 is loopback on Linux): ur_rtde's receive side
# always uses port 30004, and other test runs on this machine may hold 127.0.0.1:30004
PID = os.getpid()
HOST = f"127.{(PID >> 16) % 200 + 20}.{(PID >> 8) % 250 + 1}.{PID % 250 + 1}"
FREQUENCY = 125.0


class Server:
    """The RTDE server subprocess; its stdout lines arrive through a reader thread (a select on
    the pipe would miss lines already buffered), each wait bounded."""

    args: tuple[str, ...] = ("--host", HOST, "--port", "30004")

    def __init__(self):
        self.proc = subprocess.Popen([sys.executable, "-m", "fitngp.drivers.rtde_wire", *self.args],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                     text=True)
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        line = self._readline(10.0)
        assert line.startswith("listening"), line

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line.strip())

    def _readline(self, timeout: float) -> str:
        try:
            return self.lines.get(timeout=timeout)
        except queue.Empty:
            self.proc.kill()
            raise TimeoutError(f"the RTDE server did not answer within {timeout} s") from None

    def cmd(self, line: str) -> None:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        assert self._readline(5.0).startswith("ok")

    def close(self) -> None:
        try:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.flush()
            self.proc.wait(timeout=5)
        except Exception:
            self.proc.kill()
            self.proc.wait(timeout=5)
        finally:
            self.proc.stdin.close()


def connect_receive() -> object:
    """ur_rtde's RTDEReceiveInterface, after the driver's own timed handshake proved the server answers."""
    probe_rtde(HOST, 30004, timeout=2.0, variables=tuple(RECEIVE_VARIABLES), frequency=FREQUENCY)
    faulthandler.dump_traceback_later(30, exit=True)  # last resort: the constructor has no timeout
    try:
        return rtde_receive.RTDEReceiveInterface(HOST, FREQUENCY, RECEIVE_VARIABLES)
    finally:
        faulthandler.cancel_dump_traceback_later()


@pytest.fixture(scope="module")
def server():
    s = Server()
    yield s
    s.close()


@pytest.fixture(scope="module")
def receiver(server):
    rcv = connect_receive()
    yield UrReceiver(rcv, stale_after_s=0.1)
    rcv.disconnect()


def wait_until(pred, timeout: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return False


def test_probe_walks_the_handshake_with_the_driver_variables(server):
    result = probe_rtde(HOST, 30004, timeout=2.0, variables=tuple(RECEIVE_VARIABLES), frequency=FREQUENCY)
    assert result.controller_version == (5, 12, 0, 0) and result.is_e_series
    assert result.sample["robot_mode"] == 7
    assert len(result.sample["actual_q"]) == 6


def test_joint_positions_served_are_read_through_ur_rtde(server, receiver):
    q = [0.1, -1.2, 1.3, -0.4, 0.5, -0.6]
    server.cmd("set actual_q " + ",".join(map(str, q)))
    assert wait_until(lambda: np.allclose(receiver.joint_state().q, q))
    s1 = receiver.joint_state()
    time.sleep(0.05)
    s2 = receiver.joint_state()
    assert s2.timestamp > s1.timestamp  # the controller clock advances at the stream rate
    assert s2.qd.shape == (6,)


def test_tcp_pose_axis_angle_becomes_a_matrix(server, receiver):
    server.cmd(f"set actual_TCP_pose 0.45,-0.05,0.3,0,{np.pi},0")
    assert wait_until(lambda: np.allclose(receiver.tcp_pose()[:3, 3], [0.45, -0.05, 0.3]))
    np.testing.assert_allclose(receiver.tcp_pose()[:3, :3], np.diag([-1.0, 1.0, -1.0]), atol=1e-9)


def test_status_from_safety_bits_and_robot_mode(server, receiver):
    assert wait_until(lambda: receiver.status() is ArmStatus.OK)
    server.cmd(f"set safety_status_bits {(1 << 2) | (1 << 10)}")  # protective stop
    assert wait_until(lambda: receiver.status() is ArmStatus.PROTECTIVE_STOP)
    assert receiver.rcv.isProtectiveStopped()
    server.cmd(f"set safety_status_bits {1 << 7}")  # emergency stop
    assert wait_until(lambda: receiver.status() is ArmStatus.EMERGENCY_STOP)
    server.cmd("set safety_status_bits 1")
    server.cmd("set robot_mode 3")  # powered off
    assert wait_until(lambda: receiver.status() is ArmStatus.DISCONNECTED)
    assert "POWER_OFF" in receiver.reason
    server.cmd("set robot_mode 7")
    assert wait_until(lambda: receiver.status() is ArmStatus.OK)


def test_stalled_controller_is_caught_by_the_timestamp_watchdog(server, receiver):
    receiver.check_fresh()
    server.cmd("stall")
    try:
        assert wait_until(lambda: _raises_stale(receiver), timeout=2.0)
        assert receiver.rcv.isConnected()  # ur_rtde itself does not notice a stall
        assert receiver.status() is ArmStatus.DISCONNECTED
    finally:
        server.cmd("resume")
    assert wait_until(lambda: receiver.status() is ArmStatus.OK)


def _raises_stale(receiver: UrReceiver) -> bool:
    try:
        receiver.check_fresh()
        return False
    except StaleState:
        return True


def test_dropped_connection_keeps_last_values_in_ur_rtde_but_the_driver_refuses(server):
    rcv = connect_receive()
    try:
        receiver = UrReceiver(rcv, stale_after_s=0.1)
        q = [0.2, -1.0, 1.0, -0.3, 0.4, -0.5]
        server.cmd("set actual_q " + ",".join(map(str, q)))
        assert wait_until(lambda: np.allclose(receiver.joint_state().q, q))
        server.cmd("drop")
        assert wait_until(lambda: not rcv.isConnected())
        np.testing.assert_allclose(rcv.getActualQ(), q)  # ur_rtde keeps serving the last values ...
        with pytest.raises(ArmDisconnected):  # ... the driver does not
            receiver.joint_state()
        assert receiver.status() is ArmStatus.DISCONNECTED
    finally:
        rcv.disconnect()


# --- the control side: the whole UrArm through real ur_rtde ----------------------------------

CONTROL_HOST = f"127.{(PID >> 16) % 200 + 20}.{(PID >> 8) % 250 + 1}.{(PID + 1) % 250 + 1}"


class ControlServer(Server):
    args = ("--host", CONTROL_HOST, "--control")

    def dump(self) -> dict:
        self.proc.stdin.write("dump\n")
        self.proc.stdin.flush()
        data = json.loads(self._readline(5.0))
        assert self._readline(5.0).startswith("ok")
        return data


@pytest.fixture
def ur_cell():
    """A UR controller stand-in and a UrArm connected to it through real ur_rtde."""
    from fitngp.drivers.config import ArmConfig
    from fitngp.drivers.ur import UrArm

    server = ControlServer()
    arm = UrArm(ArmConfig(driver="ur", host=CONTROL_HOST, tcp_offset=(0.0, 0.0, 0.12, 0.0, 0.0, 0.0),
                          payload_kg=0.45, payload_cog=(0.0, 0.01, 0.04)))
    faulthandler.dump_traceback_later(60, exit=True)  # last resort: ur_rtde's constructors have no timeout
    try:
        arm.connect()
        yield server, arm
    finally:
        arm.close()  # before the server goes: else ur_rtde's threads keep reconnecting
        faulthandler.cancel_dump_traceback_later()
        server.close()


def wrist_move(q0: np.ndarray, dq: float, duration: float = 1.0, dt: float = 0.002):
    from fitngp.drivers.base import JointTrajectory

    n = int(round(duration / dt)) + 1
    t = np.linspace(0.0, 1.0, n)[:, None]
    d = np.zeros(6)
    d[5] = dq
    s = 10 * t**3 - 15 * t**4 + 6 * t**5
    ds = 30 * t**2 - 60 * t**3 + 30 * t**4
    dds = 60 * t - 180 * t**2 + 120 * t**3
    return JointTrajectory(q=q0 + s * d, qd=ds * d / duration, qdd=dds * d / duration**2, dt=dt)


SERVOJ, SERVO_STOP, SET_TCP, SET_PAYLOAD, IS_JOINTS_WITHIN, STOP_SCRIPT = 11, 16, 29, 17, 37, 255


def test_urarm_connects_and_streams_servoj_through_real_ur_rtde(ur_cell):
    server, arm = ur_cell
    assert arm.status() is ArmStatus.OK
    traj = wrist_move(arm.joint_positions(), 0.2)
    arm.execute(traj)
    # read back through rtde_receive: done means within the goal tolerance (the receive side may be a
    # package behind the last setpoint on a loaded machine); every setpoint is checked exactly below
    np.testing.assert_allclose(arm.joint_positions(), traj.q[-1], atol=arm.cfg.goal_tolerance_rad)
    d = server.dump()
    cmds = d["commands"]
    assert d["scripts"] >= 1 and set(d["script_ports"]) == {30003}  # ur_rtde uploaded its control script
    assert next(c for c in cmds if c["cmd"] == SET_TCP)["doubles"][:6] == [0.0, 0.0, 0.12, 0.0, 0.0, 0.0]
    assert next(c for c in cmds if c["cmd"] == SET_PAYLOAD)["doubles"][:4] == pytest.approx([0.45, 0.0, 0.01, 0.04])
    assert next(c for c in cmds if c["cmd"] == IS_JOINTS_WITHIN)["doubles"][:6] == pytest.approx(traj.q[-1].tolist())
    servos = [c["doubles"] for c in cmds if c["cmd"] == SERVOJ]
    assert len(servos) >= len(traj.q)  # every sample, then the goal held until the arm is there
    np.testing.assert_allclose([v[:6] for v in servos[:len(traj.q)]], traj.q, atol=1e-12)
    speed, acc, t, lookahead, gain = servos[0][6:11]
    assert t == pytest.approx(0.002) and (lookahead, gain) == (arm.cfg.servo_lookahead_s, arm.cfg.servo_gain)
    assert cmds[-1]["cmd"] == SERVO_STOP
    # nothing else: no getStepTime (ur_rtde reads its answer from a register its script may not have written yet)
    assert not [c for c in cmds if c["cmd"] not in (SERVOJ, SERVO_STOP, SET_TCP, SET_PAYLOAD, IS_JOINTS_WITHIN)]
    assert "unlock protective stop" not in [x.lower() for x in d["dashboard"]]


# --- controller setup errors, through real ur_rtde at an address that is not 127.0.0.1 --------

# ur_rtde skips its remote-control check for 127.0.0.1 and localhost only: at CONTROL_HOST it asks
# the dashboard "is in remote control" as it does on a real controller


@pytest.mark.parametrize("setup, probe, fault, says", [
    pytest.param("remote_control off", True, RemoteControlRequired, "Please enable remote control", id="local-mode"),
    pytest.param("fieldbus on", True, RegistersInUse, "already in use", id="registers-in-use"),
    pytest.param("set robot_mode 3", True, ArmPoweredOff, "POWER_OFF", id="powered-off-probe"),
    # without the probe's check ur_rtde waits 5 s for its script, which a powered-off arm never starts
    pytest.param("set robot_mode 3", False, ArmPoweredOff, "Failed to start control script", id="powered-off-ur-rtde"),
    pytest.param("script_starts off", True, ArmFault, "Failed to start control script", id="script-never-starts"),
])
def test_controller_setup_errors_are_typed_faults_that_say_what_to_do(setup, probe, fault, says):
    from fitngp.drivers.config import ArmConfig
    from fitngp.drivers.ur import UrArm, probe_controller

    assert CONTROL_HOST != "127.0.0.1"
    server = ControlServer()
    arm = UrArm(ArmConfig(driver="ur", host=CONTROL_HOST), probe=probe_controller if probe else None)
    faulthandler.dump_traceback_later(60, exit=True)
    try:
        server.cmd(setup)
        with pytest.raises(ArmFault) as err:
            arm.connect()
        assert type(err.value) is fault, err.value
        assert says in str(err.value) and CONTROL_HOST in str(err.value)
        assert err.value.hint and err.value.hint in str(err.value)  # what to do on the pendant
        assert not arm.is_connected
        if fault is RegistersInUse:
            assert "upper_range_registers" in err.value.hint
    finally:
        arm.close()
        faulthandler.cancel_dump_traceback_later()
        server.close()


def test_upper_range_registers_get_past_a_fieldbus_and_stream():
    from fitngp.drivers.config import ArmConfig
    from fitngp.drivers.ur import UrArm

    server = ControlServer()
    arm = UrArm(ArmConfig(driver="ur", host=CONTROL_HOST, upper_range_registers=True))
    faulthandler.dump_traceback_later(60, exit=True)
    try:
        server.cmd("fieldbus on")
        arm.connect()
        traj = wrist_move(arm.joint_positions(), 0.1)
        arm.execute(traj)
        # done means within the goal tolerance; the receive side may be one package behind the last setpoint
        np.testing.assert_allclose(arm.joint_positions(), traj.q[-1], atol=arm.cfg.goal_tolerance_rad)
        cmds = server.dump()["commands"]
        assert cmds and {c["register"] for c in cmds} == {24}  # every command in registers 24–47
        servos = [c["doubles"][:6] for c in cmds if c["cmd"] == SERVOJ]
        np.testing.assert_allclose(servos[-1], traj.q[-1], atol=1e-12)  # the goal, read from the upper doubles
    finally:
        arm.close()
        faulthandler.cancel_dump_traceback_later()
        server.close()


def test_close_stops_the_control_script(ur_cell):
    server, arm = ur_cell
    arm.execute(wrist_move(arm.joint_positions(), 0.05))
    assert server.dump()["state"]["runtime_state"] == 2  # PLAYING: ur_rtde's script runs
    arm.close()
    d = server.dump()
    assert d["commands"][-1]["cmd"] == STOP_SCRIPT
    assert d["state"]["runtime_state"] == 1  # STOPPED: nothing of ours keeps running on the controller


DROP_CHILD = r"""
import json, os, sys
import numpy as np
from fitngp.drivers.base import JointTrajectory
from fitngp.drivers.config import ArmConfig
from fitngp.drivers.ur import UrArm

def say(**kw):
    print(json.dumps(kw), flush=True)

arm = UrArm(ArmConfig(driver="ur", host=sys.argv[1]))
arm.connect()
q0 = arm.joint_positions()
say(event="connected", q0=q0.tolist())
n, T = 501, 1.0
t = np.linspace(0.0, 1.0, n)[:, None]
d = np.zeros(6); d[5] = 0.2
s = 10 * t**3 - 15 * t**4 + 6 * t**5
ds = 30 * t**2 - 60 * t**3 + 30 * t**4
dds = 60 * t - 180 * t**2 + 120 * t**3
sys.stdin.readline()  # the test arms the drop
try:
    arm.execute(JointTrajectory(q=q0 + s * d, qd=ds * d / T, qdd=dds * d / T**2, dt=0.002))
    say(event="first", result="executed")
except Exception as e:
    say(event="first", result=type(e).__name__, message=str(e))
say(event="status", status=arm.status().value)
q = q0 + d  # where the arm was going (its joints cannot be read now)
try:
    arm.execute(JointTrajectory(q=q - s * d / 4, qd=-ds * d / 4 / T, qdd=-dds * d / 4 / T**2, dt=0.002))
    say(event="second", result="executed")
except Exception as e:
    say(event="second", result=type(e).__name__, message=str(e))
os._exit(0)  # leave ur_rtde's reconnecting threads behind without their teardown
"""


def test_a_drop_mid_stream_shows_ur_rtdes_resend_and_nothing_more_is_sent(tmp_path):
    """Runs the arm in a child process: after such a drop ur_rtde's own reconnecting threads
    have been seen to take the process down, which must not take pytest with it."""
    server = ControlServer()
    err_path = tmp_path / "child.err"
    with open(err_path, "w") as err:
        child = subprocess.Popen([sys.executable, "-c", DROP_CHILD, CONTROL_HOST], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, stderr=err, text=True)
    events: queue.Queue[dict] = queue.Queue()
    threading.Thread(target=lambda: [events.put(json.loads(x)) for x in child.stdout if x.startswith("{")],
                     daemon=True).start()
    got: dict = {}
    hung = False
    try:
        connected = events.get(timeout=20)
        assert connected["event"] == "connected"
        server.cmd("drop_after_servo 30")  # the RTDE connections close right after the 30th servoJ from now
        child.stdin.write("go\n")
        child.stdin.flush()
        deadline = time.monotonic() + 20
        while len(got) < 3 and time.monotonic() < deadline:
            try:
                e = events.get(timeout=0.2)
                got[e["event"]] = e
            except queue.Empty:
                if child.poll() is not None:
                    break
        try:
            child.wait(timeout=10)
        except subprocess.TimeoutExpired:
            hung = True
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=5)
        child.stdin.close()
        cmds = server.dump()["commands"]
        server.close()
    stderr_tail = err_path.read_text(errors="replace")[-1500:]
    assert not hung, f"the child hung after the drop; its stderr:\n{stderr_tail}"
    traj = wrist_move(np.asarray(connected["q0"]), 0.2)
    first = next(c["connection"] for c in cmds if c["cmd"] == SERVOJ)  # the control interface's connection
    before = [c["doubles"][:6] for c in cmds if c["connection"] == first and c["cmd"] == SERVOJ]
    after = [c for c in cmds if c["connection"] > first]  # on the connections ur_rtde opened by itself
    replays = [c["doubles"][:6] for c in after if c["cmd"] == SERVOJ]
    # ur_rtde may reconnect by itself and send the failed servoJ again (the trap): then that
    # setpoint is a sample of the checked plan a step or so past the last one received, and it
    # is the only motion command after the drop — the driver sent nothing more
    assert len(replays) <= 1
    if replays:
        k = int(np.argmin(np.abs(traj.q - np.asarray(replays[0])).max(axis=1)))
        np.testing.assert_allclose(replays[0], traj.q[k], atol=1e-12)
        assert len(before) - 1 <= k <= len(before) + 5
    assert all(c["cmd"] in (SERVOJ, SERVO_STOP, STOP_SCRIPT) for c in after)
    if child.returncode < 0:  # killed by a signal inside ur_rtde: report it, check what got out
        warnings.warn(f"ur_rtde crashed the process after the drop (signal {-child.returncode}); "
                      f"events before: {sorted(got)}; stderr: {stderr_tail[-300:]}", stacklevel=1)
        assert got.get("first", {}).get("result", "ArmDisconnected") == "ArmDisconnected"
        return
    assert child.returncode == 0, stderr_tail
    assert got["first"]["result"] == "ArmDisconnected"  # the driver noticed the drop
    assert got["status"]["status"] == "disconnected"
    assert got["second"]["result"] == "ArmDisconnected"  # and refuses to move on that connection
