"""ur_rtde's own RTDEReceiveInterface against a small RTDE controller in another process.

The server (fitngp.drivers.rtde_wire, `python -m fitngp.drivers.rtde_wire`) speaks the public RTDE
protocol: protocol version, controller version, output setup, start/pause, data packages. It
runs in a subprocess because ur_rtde's constructor holds the GIL. The driver's read side
(UrReceiver: joint state, TCP pose, status from the safety bits and robot mode, staleness
watchdog) then runs on real ur_rtde data. Guards against hanging: the driver's own timed probe
walks the same handshake first, and a faulthandler watchdog ends the run if ur_rtde's untimed
constructor ever blocks anyway.
"""

from __future__ import annotations

import faulthandler
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import rtde_receive

from fitngp.drivers.base import ArmDisconnected, ArmStatus, StaleState
from fitngp.drivers.rtde_wire import probe_rtde
from fitngp.drivers.ur import RECEIVE_VARIABLES, UrReceiver

# a loopback address of our own (all of 127/8 is loopback on Linux): ur_rtde's receive side
# always uses port 30004, and other test runs on this machine may hold 127.0.0.1:30004
PID = os.getpid()
HOST = f"127.{(PID >> 16) % 200 + 20}.{(PID >> 8) % 250 + 1}.{PID % 250 + 1}"
FREQUENCY = 125.0


class Server:
    def __init__(self):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "fitngp.drivers.rtde_wire", "--host", HOST, "--port", "30004"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self._readline(10.0)
        assert line.startswith("listening"), line

    def _readline(self, timeout: float) -> str:
        import selectors

        sel = selectors.DefaultSelector()
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        if not sel.select(timeout):
            self.proc.kill()
            raise TimeoutError(f"the RTDE server did not answer within {timeout} s: {self.proc.stderr.read()}")
        return self.proc.stdout.readline().strip()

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
