"""The UR driver in a child process (fitngp.drivers.ur_process): the same Arm behaviour, faults
arrive as the same classes and messages, stop() reaches a running move, a dead child is
ArmDisconnected, and through real ur_rtde a mid-stream drop — which can crash ur_rtde's
process — is a clean fault in the app, which reconnects with a fresh child."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from fitngp.drivers.base import ArmDisconnected, ArmFault, ArmStatus, JointTrajectory, LimitViolation
from fitngp.drivers.config import ArmConfig
from fitngp.drivers.ur_process import UrArmProcess

TESTS = str(Path(__file__).resolve().parent)


def move(q0: np.ndarray, joint: int, dq: float, duration: float, dt: float = 0.002) -> JointTrajectory:
    n = int(round(duration / dt)) + 1
    t = np.linspace(0.0, 1.0, n)[:, None]
    d = np.zeros(6)
    d[joint] = dq
    s = 10 * t**3 - 15 * t**4 + 6 * t**5
    ds = 30 * t**2 - 60 * t**3 + 30 * t**4
    dds = 60 * t - 180 * t**2 + 120 * t**3
    return JointTrajectory(q=q0 + s * d, qd=ds * d / duration, qdd=dds * d / duration**2, dt=dt)


@pytest.fixture(scope="module")
def arm():
    a = UrArmProcess(ArmConfig(driver="ur", host="child-fake-ur"), use_probe=False, extra_sys_path=[TESTS],
                     sdk_path="contract.fake_ur_rtde:fake_sdk_autocreate")
    a.connect()
    yield a
    a.close()


def test_reads_and_moves_through_the_child(arm):
    assert arm.is_connected and arm.status() is ArmStatus.OK
    q0 = arm.joint_positions()
    np.testing.assert_allclose(q0, [0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
    assert arm.tcp_pose().shape == (4, 4)
    traj = move(q0, 5, 0.1, 0.8)
    arm.execute(traj)
    np.testing.assert_allclose(arm.joint_positions(), traj.q[-1], atol=1e-9)


def test_faults_come_back_as_the_same_class_and_message(arm):
    far = move(arm.joint_positions() + 0.2, 5, 0.1, 0.8)
    with pytest.raises(LimitViolation, match="the plan starts 0.2000 rad from the measured joint") as err:
        arm.execute(far)
    assert err.value.hint == LimitViolation.hint or "re-plan" in err.value.hint
    assert str(err.value).count(" — ") == 1  # the hint is not appended twice


def test_stop_from_another_thread_reaches_a_running_move(arm):
    traj = move(arm.joint_positions(), 5, 0.5, 2.0)
    box: dict = {}

    def run():
        try:
            arm.execute(traj)
        except BaseException as e:  # noqa: BLE001 - handed to the test
            box["error"] = e
    t = threading.Thread(target=run, daemon=True)
    t.start()
    deadline = time.monotonic() + 3.0
    while arm.status() is not ArmStatus.MOVING and time.monotonic() < deadline:
        time.sleep(0.02)
    assert arm.status() is ArmStatus.MOVING  # queries answer while the move runs
    time.sleep(0.2)
    t0 = time.monotonic()
    arm.stop()
    assert time.monotonic() - t0 < 0.1
    t.join(3.0)
    assert isinstance(box.get("error"), ArmFault) and "stopped on request" in str(box["error"])
    assert np.abs(arm.joint_positions() - traj.q[-1]).max() > 0.1


def test_a_dead_child_is_disconnected_and_a_new_connect_starts_another():
    a = UrArmProcess(ArmConfig(driver="ur", host="child-fake-ur-2"), use_probe=False, extra_sys_path=[TESTS],
                     sdk_path="contract.fake_ur_rtde:fake_sdk_autocreate")
    a.connect()
    try:
        a._proc.kill()  # what a crash inside ur_rtde looks like from here
        a._proc.join(2.0)
        with pytest.raises(ArmDisconnected, match="process died"):
            a.joint_positions()
        assert a.status() is ArmStatus.DISCONNECTED and "signal" in a.status_reason
        a.stop()  # still never raises
        a.connect()
        assert a.status() is ArmStatus.OK
    finally:
        a.close()
        a.close()
    assert a.status() is ArmStatus.DISCONNECTED


def test_a_child_that_dies_between_the_check_and_the_send_is_disconnected(monkeypatch):
    """ur_rtde can crash the child a moment after it answered (seen in the 50-run drop loop):
    a send on its broken pipe is ArmDisconnected, and close() still never raises."""
    a = UrArmProcess(ArmConfig(driver="ur", host="child-fake-ur-3"), use_probe=False, extra_sys_path=[TESTS],
                     sdk_path="contract.fake_ur_rtde:fake_sdk_autocreate")
    a.connect()
    a._proc.kill()
    a._proc.join(2.0)
    monkeypatch.setattr(a, "_alive", lambda: True)  # it looked alive a moment ago
    with pytest.raises(ArmDisconnected, match="process died"):
        a.joint_positions()
    with pytest.raises(ArmDisconnected, match="process died"):
        a.recover()
    a.close()  # never raises
    monkeypatch.undo()
    assert a.status() is ArmStatus.DISCONNECTED


def test_real_ur_rtde_drop_mid_stream_is_a_clean_fault_in_the_app(tmp_path):
    """Against the loopback UR controller: ur_rtde in the child may crash on the drop; the app
    gets ArmDisconnected either way and reconnects with a fresh child."""
    from test_driver_ur_loopback import CONTROL_HOST, ControlServer

    server = ControlServer()
    a = UrArmProcess(ArmConfig(driver="ur", host=CONTROL_HOST))
    try:
        a.connect()
        q0 = a.joint_positions()
        a.execute(move(q0, 5, 0.1, 0.8))
        server.cmd("drop_after_servo 30")
        with pytest.raises(ArmDisconnected):
            a.execute(move(a.joint_positions(), 5, -0.1, 0.8))
        assert a.status() is ArmStatus.DISCONNECTED
        a.close()
        a.connect()  # a fresh child, a fresh ur_rtde
        a.execute(move(a.joint_positions(), 5, 0.05, 0.5))
        assert a.status() is ArmStatus.OK
    finally:
        a.close()
        server.close()


def test_a_setup_fault_crosses_the_process_boundary_with_its_class_and_hint():
    """Real ur_rtde in the child, the loopback controller in local mode: the app gets the typed
    fault that says what to do on the pendant."""
    from test_driver_ur_loopback import CONTROL_HOST, ControlServer

    from fitngp.drivers.base import RemoteControlRequired

    server = ControlServer()
    a = UrArmProcess(ArmConfig(driver="ur", host=CONTROL_HOST))
    try:
        server.cmd("remote_control off")
        with pytest.raises(RemoteControlRequired, match="Please enable remote control") as err:
            a.connect()
        assert err.value.hint == RemoteControlRequired.hint
    finally:
        a.close()
        server.close()
