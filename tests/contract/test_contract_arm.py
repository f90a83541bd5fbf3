"""The ``Arm`` contract: what every arm driver does, whatever is behind it.

Runs against the simulated arm (SimWorld + SimArm, in real time) always, against the UR driver
over its ur_rtde-signature fake always (in this process and in its child process), and against a
real UR when ``FITNGP_UR_HOST`` names its controller (skipped otherwise, with the reason shown).
On hardware the tests MOVE the arm: small minimum-jerk moves of the last wrist joint (≤ 0.3 rad)
within the configured limits — clear the cell first.
"""

from __future__ import annotations

import itertools
import os
import threading
import time

import numpy as np
import pytest

from contract.fake_ur_rtde import FAKES, FakeController, fake_probe, fake_sdk
from fitngp.drivers.base import Arm, ArmFault, ArmStatus, JointTrajectory, LimitViolation
from fitngp.drivers.config import ArmConfig

UR_HOST = os.environ.get("FITNGP_UR_HOST", "")
_ids = itertools.count()


def _sim_arm():
    from fitngp.drivers.config import CameraConfig
    from fitngp.sim.arm import SimArm
    from fitngp.sim.config import SimConfig
    from fitngp.sim.world import SimWorld

    world = SimWorld(SimConfig(realtime=True), ArmConfig(), CameraConfig())
    return SimArm(world), lambda: None


def _ur_fake_arm():
    from fitngp.drivers.ur import UrArm

    cfg = ArmConfig(driver="ur", host=f"contract-ur-{next(_ids)}")
    FAKES[cfg.host] = FakeController(q0=cfg.home)
    return UrArm(cfg, sdk=fake_sdk(), probe=fake_probe()), lambda: FAKES.pop(cfg.host, None)


def _ur_process_fake_arm():
    from pathlib import Path

    from fitngp.drivers.ur_process import UrArmProcess

    tests = str(Path(__file__).resolve().parents[1])
    cfg = ArmConfig(driver="ur", host=f"contract-ur-process-{next(_ids)}")
    return UrArmProcess(cfg, sdk_path="contract.fake_ur_rtde:fake_sdk_autocreate", use_probe=False,
                        extra_sys_path=[tests]), lambda: None


def _ur_hardware_arm():
    from fitngp.drivers.factory import make_arm

    return make_arm(ArmConfig(driver="ur", host=UR_HOST)), lambda: None  # what the cell builds


@pytest.fixture(params=[
    pytest.param(_sim_arm, id="sim"),
    pytest.param(_ur_fake_arm, id="ur-fake"),
    pytest.param(_ur_process_fake_arm, id="ur-process-fake"),
    pytest.param(_ur_hardware_arm, id="ur-hardware", marks=[
        pytest.mark.hardware,
        pytest.mark.skipif(not UR_HOST, reason="set FITNGP_UR_HOST=<controller address> to run on a real UR")]),
])
def arm(request):
    arm, cleanup = request.param()
    arm.connect()
    yield arm
    arm.close()
    cleanup()


def limits(arm) -> ArmConfig:
    return getattr(arm, "cfg", None) or arm.config


def wrist_move(arm, dq: float, dt: float = 0.008) -> JointTrajectory:
    """A minimum-jerk move of the last joint by ``dq`` from where the arm is, at 80 % of the
    tightest configured limit."""
    cfg = limits(arm)
    q0 = arm.joint_positions()
    a = abs(dq)
    duration = max(1.875 * a / cfg.max_velocity, np.sqrt(5.774 * a / cfg.max_acceleration),
                   np.cbrt(60 * a / cfg.max_jerk)) / 0.8
    n = int(np.ceil(duration / dt)) + 1
    T = (n - 1) * dt
    t = np.linspace(0.0, 1.0, n)[:, None]
    d = np.zeros(6)
    d[5] = dq
    s = 10 * t**3 - 15 * t**4 + 6 * t**5
    ds = 30 * t**2 - 60 * t**3 + 30 * t**4
    dds = 60 * t - 180 * t**2 + 120 * t**3
    return JointTrajectory(q=q0 + s * d, qd=ds * d / T, qdd=dds * d / T**2, dt=dt)


def test_implements_the_protocol_and_reports_ok(arm):
    assert isinstance(arm, Arm)
    assert arm.is_connected
    assert arm.status() is ArmStatus.OK


def test_state_is_in_radians_and_metres_with_a_rigid_tcp_pose(arm):
    cfg = limits(arm)
    s1 = arm.joint_state()
    q = arm.joint_positions()
    assert q.shape == (6,) and np.all(np.isfinite(q))
    assert np.all(q >= np.asarray(cfg.joint_lower)) and np.all(q <= np.asarray(cfg.joint_upper))
    time.sleep(0.01)
    assert arm.joint_state().timestamp >= s1.timestamp
    T = arm.tcp_pose()
    assert T.shape == (4, 4)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-6)
    assert np.linalg.norm(T[:3, 3]) < 1.5  # metres, not millimetres


def test_executes_a_small_move_to_its_goal(arm):
    traj = wrist_move(arm, 0.05)
    arm.execute(traj)
    assert np.abs(arm.joint_positions() - traj.q[-1]).max() < 0.005
    assert arm.status() is ArmStatus.OK


def test_limit_violation_moves_nothing(arm):
    cfg = limits(arm)
    q0 = arm.joint_positions()
    traj = wrist_move(arm, 0.05)
    q = traj.q.copy()
    q[len(q) // 2:, 0] = cfg.joint_upper[0] + 0.1  # beyond joint 1's limit halfway
    with pytest.raises(LimitViolation):
        arm.execute(JointTrajectory(q=q, qd=traj.qd, qdd=traj.qdd, dt=traj.dt))
    assert np.abs(arm.joint_positions() - q0).max() < 1e-3


def test_a_plan_that_does_not_start_at_the_arm_is_refused(arm):
    q0 = arm.joint_positions()
    traj = wrist_move(arm, 0.05)
    shifted = JointTrajectory(q=traj.q + np.array([0, 0, 0, 0, 0.1, 0]), qd=traj.qd, qdd=traj.qdd, dt=traj.dt)
    with pytest.raises(LimitViolation):
        arm.execute(shifted)
    assert np.abs(arm.joint_positions() - q0).max() < 1e-3


def test_stop_from_another_thread_ends_the_move_at_once(arm):
    traj = wrist_move(arm, 0.3)
    assert traj.duration > 0.5
    box: dict = {}

    def run():
        try:
            arm.execute(traj)
        except BaseException as e:  # noqa: BLE001 - handed to the test
            box["error"] = e
    t = threading.Thread(target=run, daemon=True)
    t.start()
    time.sleep(min(0.2, traj.duration / 4))
    t0 = time.monotonic()
    arm.stop()
    assert time.monotonic() - t0 < 0.2  # stop() never blocks long
    t.join(2.0)
    assert not t.is_alive(), "execute() did not return after stop()"
    assert isinstance(box.get("error"), ArmFault)
    assert np.abs(arm.joint_positions() - traj.q[-1]).max() > 0.05  # stopped short of the goal


def test_stop_when_idle_is_harmless(arm):
    arm.stop()
    arm.stop()
    assert arm.status() is ArmStatus.OK
    arm.execute(wrist_move(arm, -0.02))  # the next planned move still runs


def test_close_is_idempotent_and_leaves_it_disconnected(arm):
    arm.close()
    arm.close()
    assert not arm.is_connected
    assert arm.status() is ArmStatus.DISCONNECTED
