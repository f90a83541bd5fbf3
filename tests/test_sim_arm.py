"""The simulated arm: motion in simulated time, limits checked before moving, stop, injected faults."""

import threading
import time

import numpy as np
import pytest

from fitngp.cell.scan.trajectory import motion_limits, rest_to_rest
from fitngp.config import Config, with_overrides
from fitngp.drivers.base import (
    Arm,
    ArmDisconnected,
    ArmFault,
    ArmStatus,
    JointTrajectory,
    LimitViolation,
    ProtectiveStop,
    StaleState,
)
from fitngp.sim.arm import SimArm
from fitngp.sim.world import SimWorld

DT = 0.002


def make(**faults):
    cfg = Config()
    if faults:
        cfg = with_overrides(cfg, sim={"faults": faults})
    world = SimWorld(cfg.sim, cfg.arm, cfg.camera)
    arm = SimArm(world)
    arm.connect()
    return cfg, world, arm


def move(cfg, world, dq=(0.3, -0.2, 0.25, 0.1, -0.15, 0.4), dwell=0.0):
    q0 = world.q.copy()
    return rest_to_rest(q0, q0 + np.asarray(dq), motion_limits(cfg.arm), DT, dwell_s=dwell)


def test_sim_arm_is_an_arm_and_moves_in_simulated_time():
    cfg, world, arm = make()
    assert isinstance(arm, Arm) and arm.status() == ArmStatus.OK
    tr = move(cfg, world)
    t0 = time.perf_counter()
    arm.execute(tr)
    assert time.perf_counter() - t0 < 0.5 * tr.duration  # not real time
    assert np.array_equal(world.q, tr.q[-1])
    assert world.time == pytest.approx(tr.duration, abs=1e-9)
    st = arm.joint_state()
    assert st.timestamp == pytest.approx(tr.duration)
    assert np.abs(st.q - tr.q[-1]).max() < 10 * cfg.sim.errors.joint_noise_std_rad + 1e-12
    # the controller reports NOMINAL FK of its reading; the flange really is elsewhere by the
    # encoder offsets (millimetres, as on a real arm)
    T_rep = arm.tcp_pose()
    assert np.abs(T_rep - world.nominal_kin.fk(st.q)).max() < 1e-3
    err_mm = np.linalg.norm(T_rep[:3, 3] - world.true_base_T_tcp()[:3, 3]) * 1000
    assert 0.05 < err_mm < 5.0
    assert arm.status() == ArmStatus.OK


def test_limits_checked_before_anything_moves():
    cfg, world, arm = make()
    q_before, t_before = world.q.copy(), world.time
    tr = move(cfg, world)
    fast = JointTrajectory(tr.q, tr.qd * 1.5, tr.qdd, tr.dt)  # speeds over the limit
    with pytest.raises(LimitViolation, match="speed"):
        arm.execute(fast)
    lying = JointTrajectory(tr.q[::4], tr.qd[::4], tr.qdd[::4], tr.dt)  # 4x faster than it says
    with pytest.raises(LimitViolation, match="between samples"):
        arm.execute(lying)
    far = rest_to_rest(world.q + 0.05, world.q + 0.3, motion_limits(cfg.arm), DT)
    with pytest.raises(LimitViolation, match="starts"):
        arm.execute(far)
    q_out = world.q.copy()
    q_out[2] = 3.3  # the elbow beyond its 3.1416 rad limit
    out = rest_to_rest(world.q, q_out, motion_limits(cfg.arm), DT)
    with pytest.raises(LimitViolation, match="outside"):
        arm.execute(out)
    assert np.array_equal(world.q, q_before) and world.time == t_before
    assert arm.status() == ArmStatus.OK


def test_stop_from_another_thread_halts_within_one_control_period():
    cfg = with_overrides(Config(), sim={"realtime": True})
    world = SimWorld(cfg.sim, cfg.arm, cfg.camera)
    arm = SimArm(world)
    arm.connect()
    tr = move(cfg, world, dq=(1.0, 0.0, 0.0, 0.0, 0.0, 0.0))  # ~1.5 s
    errors = []
    done = threading.Event()

    def run():
        try:
            arm.execute(tr)
        except ArmFault as e:
            errors.append((e, time.monotonic()))
        done.set()

    th = threading.Thread(target=run)
    th.start()
    time.sleep(0.3)
    assert arm.status() == ArmStatus.MOVING
    t_stop = time.monotonic()
    arm.stop()
    assert done.wait(1.0)
    th.join()
    (e, t_raised), = errors
    assert "stopped" in str(e)
    assert arm.halted_at - arm.stop_requested_at <= tr.dt + 1e-12  # simulated time
    assert t_raised - t_stop < 0.05  # wall clock, with thread-switch slack
    # it stood still where it was: mid-move, on the trajectory
    i = int(np.argmin(np.abs(tr.q[:, 0] - world.q[0])))
    assert 0 < i < len(tr.q) - 1 and np.abs(tr.q[i] - world.q).max() < 1e-12
    assert arm.status() == ArmStatus.OK
    arm.execute(rest_to_rest(world.q, world.q + 0.01, motion_limits(cfg.arm), DT))  # it moves again


def test_protective_stop_at_the_kth_move_until_the_operator_clears_it():
    cfg, world, arm = make(protective_stop_at_view=2)
    arm.execute(move(cfg, world))
    arm.execute(move(cfg, world, dq=(-0.3, 0.2, -0.25, -0.1, 0.15, -0.4)))
    tr = move(cfg, world)
    with pytest.raises(ProtectiveStop):
        arm.execute(tr)
    assert arm.status() == ArmStatus.PROTECTIVE_STOP
    assert not np.allclose(world.q, tr.q[0]) and not np.allclose(world.q, tr.q[-1])  # stopped midway
    arm.joint_state()  # the state stream still works
    q_stopped = world.q.copy()
    again = rest_to_rest(world.q, tr.q[-1], motion_limits(cfg.arm), DT)
    with pytest.raises(ProtectiveStop):
        arm.execute(again)
    assert np.array_equal(world.q, q_stopped)  # nothing moved
    assert arm.status() == ArmStatus.PROTECTIVE_STOP
    world.clear_protective_stop()  # the operator, on the pendant
    assert arm.status() == ArmStatus.OK
    arm.execute(again)  # once only: this move completes
    assert np.array_equal(world.q, tr.q[-1])


def test_disconnect_midway_then_reconnect():
    cfg, world, arm = make(disconnect_at_view=0)
    tr = move(cfg, world)
    with pytest.raises(ArmDisconnected):
        arm.execute(tr)
    assert not arm.is_connected and arm.status() == ArmStatus.DISCONNECTED
    with pytest.raises(ArmDisconnected):
        arm.joint_state()
    arm.connect()
    assert arm.status() == ArmStatus.OK
    arm.execute(rest_to_rest(world.q, tr.q[-1], motion_limits(cfg.arm), DT))
    assert np.array_equal(world.q, tr.q[-1])


def test_stall_freezes_timestamps_then_stale_state():
    cfg, world, arm = make(stall_at_view=1)
    arm.execute(move(cfg, world))
    tr = move(cfg, world, dq=(-0.3, 0.2, -0.25, -0.1, 0.15, -0.4))
    with pytest.raises(StaleState):
        arm.execute(tr)
    assert arm.status() == ArmStatus.DISCONNECTED
    with pytest.raises(StaleState):
        arm.joint_state()
    arm.connect()
    st1 = arm.joint_state()
    arm.execute(rest_to_rest(world.q, tr.q[-1], motion_limits(cfg.arm), DT))
    assert arm.joint_state().timestamp > st1.timestamp
