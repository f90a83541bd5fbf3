"""The UR driver at the ur_rtde boundary, through a fake with ur_rtde's signatures and failure
behaviour (tests/contract/fake_ur_rtde.py): units and conventions, stop from another thread,
stale data, no replayed move, protective stops, limits checked before anything is sent."""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import itertools
import re
import socket
import threading
import time

import numpy as np
import pytest
from contract.fake_ur_rtde import (
    FAKES,
    FakeController,
    FakeDashboardClient,
    FakeRTDEControlInterface,
    FakeRTDEReceiveInterface,
    fake_probe,
    fake_sdk,
)

from fitngp.drivers import ur
from fitngp.drivers.base import (
    ArmDisconnected,
    ArmFault,
    ArmPoweredOff,
    ArmStatus,
    JointTrajectory,
    LimitViolation,
    ProtectiveStop,
    RegistersInUse,
    RemoteControlRequired,
    StaleState,
)
from fitngp.drivers.config import ArmConfig
from fitngp.drivers.ur import RECEIVE_VARIABLES, UrArm, probe_controller

HOME = np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
_ids = itertools.count()


def ramp(q0: np.ndarray, dq: np.ndarray, duration: float, dt: float = 0.002) -> JointTrajectory:
    """A rest-to-rest minimum-jerk (quintic) move from q0 by dq, with analytic qd and qdd."""
    n = max(2, int(round(duration / dt)) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    s = 10 * t**3 - 15 * t**4 + 6 * t**5
    ds = 30 * t**2 - 60 * t**3 + 30 * t**4
    dds = 60 * t - 180 * t**2 + 120 * t**3
    T = (n - 1) * dt
    return JointTrajectory(q=q0 + s * dq, qd=ds * dq / T, qdd=dds * dq / T**2, dt=dt)


@pytest.fixture
def cell():
    """A fake controller and a connected UrArm on it."""
    host = f"fake-ur-{next(_ids)}"
    c = FakeController(q0=HOME)
    FAKES[host] = c
    cfg = ArmConfig(driver="ur", host=host, stale_after_s=0.1, tcp_offset=(0.0, 0.0, 0.15, 0.0, 0.0, 0.0),
                    payload_kg=0.42, payload_cog=(0.0, 0.01, 0.05), settle_timeout_s=0.5,
                    max_velocity=2.0, max_acceleration=30.0, max_jerk=2000.0)
    arm = UrArm(cfg, sdk=fake_sdk(), probe=fake_probe())
    arm.connect()
    yield c, arm
    arm.close()
    FAKES.pop(host, None)


def run_in_thread(fn, timeout: float = 5.0):
    """Run fn in a thread; return (thread, box) where box gets 'result' or 'error'."""
    box: dict = {}

    def target():
        try:
            box["result"] = fn()
        except BaseException as e:  # noqa: BLE001 - handed to the test
            box["error"] = e
    t = threading.Thread(target=target, daemon=True)
    t.start()
    return t, box


# --- the fake matches ur_rtde's real signatures ---------------------------------------------


def _real_params(cls, name: str) -> list[tuple[str, bool]]:
    doc = getattr(cls, name).__doc__.strip().splitlines()
    line = next(ln for ln in doc if ln.startswith(name + "(") or re.match(r"\d+\. " + name + r"\(", ln))
    line = re.sub(r"^\d+\. ", "", line)
    inner = line[line.index("(") + 1:line.rindex(") ->")]
    params = [p.strip() for p in re.split(r",(?![^\[]*\])", inner) if p.strip()]
    return [(p.split(":")[0].strip(), "=" in p) for p in params[1:]]


@pytest.mark.parametrize("real_mod, cls_name, fake, methods", [
    ("rtde_control", "RTDEControlInterface", FakeRTDEControlInterface,
     ["__init__", "servoJ", "servoStop", "initPeriod", "waitPeriod", "getStepTime", "setTcp", "setPayload",
      "isJointsWithinSafetyLimits", "isProgramRunning", "reuploadScript", "isConnected", "disconnect", "stopJ",
      "stopScript"]),
    ("rtde_receive", "RTDEReceiveInterface", FakeRTDEReceiveInterface,
     ["__init__", "getActualQ", "getActualQd", "getActualTCPPose", "getTimestamp", "isConnected",
      "isProtectiveStopped", "isEmergencyStopped", "getSafetyStatusBits", "getRobotMode", "disconnect"]),
    ("dashboard_client", "DashboardClient", FakeDashboardClient,
     ["__init__", "connect", "stop", "unlockProtectiveStop", "disconnect", "isConnected"]),
])
def test_fake_has_ur_rtde_signatures(real_mod, cls_name, fake, methods):
    mod = importlib.import_module(real_mod)
    real = getattr(mod, cls_name)
    for m in methods:
        want = _real_params(real, m)
        got = list(inspect.signature(getattr(fake, m)).parameters.values())[1:]
        assert len(got) == len(want), (m, want, got)
        for (wname, wdefault), p in zip(want, got):
            assert (p.default is not inspect.Parameter.empty) == wdefault, (m, wname, p)
            if re.fullmatch(r"arg\d+", wname):  # pybind positional-only
                assert p.kind is inspect.Parameter.POSITIONAL_ONLY, (m, wname, p)
            else:
                assert p.name == wname, (m, wname, p)


# --- connect, units, conventions ------------------------------------------------------------


def test_connect_sets_tcp_and_payload_from_config(cell):
    c, arm = cell
    assert ("setTcp", ([0.0, 0.0, 0.15, 0.0, 0.0, 0.0],)) in c.log
    assert ("setPayload", (0.42, [0.0, 0.01, 0.05])) in c.log
    assert arm.is_connected and arm.status() is ArmStatus.OK


def test_joint_state_in_radians_and_tcp_pose_as_matrix(cell):
    c, arm = cell
    np.testing.assert_allclose(arm.joint_positions(), HOME)
    c.tcp_pose = [0.4, -0.1, 0.3, 0.0, np.pi, 0.0]  # axis-angle: π about y
    T = arm.tcp_pose()
    np.testing.assert_allclose(T[:3, 3], [0.4, -0.1, 0.3])
    np.testing.assert_allclose(T[:3, :3], np.diag([-1.0, 1.0, -1.0]), atol=1e-12)
    c.tcp_pose = [0.0, 0.0, 0.5, 0.0, 0.0, np.pi / 2]
    np.testing.assert_allclose(arm.tcp_pose()[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)


def test_receive_subscribes_only_to_what_it_reads(cell):
    _, arm = cell
    assert arm._rcv.variables == RECEIVE_VARIABLES


def test_execute_streams_servoj_at_step_time_and_reaches_goal(cell):
    c, arm = cell
    traj = ramp(HOME, np.array([0.1, -0.05, 0.05, 0.0, 0.0, 0.1]), 0.2, dt=0.01)  # planned at 10 ms
    arm.execute(traj)
    servos = [args for name, args in c.log if name == "servoJ"]
    assert len(servos) >= 101  # resampled to the 2 ms controller step: 0.2 s / 2 ms + 1
    q, speed, acc, t, lookahead, gain = servos[0]
    assert t == pytest.approx(0.002)
    assert (lookahead, gain) == (arm.cfg.servo_lookahead_s, arm.cfg.servo_gain)
    np.testing.assert_allclose(servos[50][0], np.array([np.interp(0.1, np.arange(21) * 0.01, traj.q[:, j])
                                                        for j in range(6)]), atol=1e-9)
    np.testing.assert_allclose(servos[-1][0], traj.q[-1])
    np.testing.assert_allclose(arm.joint_positions(), traj.q[-1])
    assert c.log[-1][0] == "servoStop"
    assert ("isJointsWithinSafetyLimits", (traj.q[-1].tolist(),)) in c.log
    assert not [m for m in c.motion_commands() if m[0] != "servoJ"]  # never moveJ


# --- limits before anything is sent ---------------------------------------------------------


@pytest.mark.parametrize("break_it, words", [
    (lambda t: dataclasses.replace(t, q=t.q + np.array([0, 0, 2.0, 0, 0, 0]) * (np.arange(len(t.q)) > 5)[:, None]),
     "outside"),
    (lambda t: dataclasses.replace(t, qd=t.qd * 50), "speed"),
    (lambda t: dataclasses.replace(t, qdd=t.qdd * 500), "acceleration"),
    (lambda t: dataclasses.replace(t, q=t.q[:, :5]), "shape"),
    (lambda t: dataclasses.replace(t, q=t.q + 0.05), "starts"),
    (lambda t: dataclasses.replace(t, q=np.where(np.arange(len(t.q))[:, None] == 3, np.nan, t.q)), "non-finite"),
])
def test_limit_violation_sends_nothing(cell, break_it, words):
    c, arm = cell
    bad = break_it(ramp(HOME, np.array([0.0, 0.0, 0.1, 0.0, 0.0, 0.0]), 0.2))
    n_log = len(c.log)
    with pytest.raises(LimitViolation, match=words):
        arm.execute(bad)
    assert c.motion_commands() == [] and len(c.log) == n_log


def test_controller_safety_limits_refuse_goal(cell):
    c, arm = cell
    c.within_safety_limits = False
    with pytest.raises(LimitViolation, match="safety limits"):
        arm.execute(ramp(HOME, np.full(6, 0.05), 0.2))
    assert c.motion_commands() == []


# --- stop from another thread ---------------------------------------------------------------


def test_stop_from_another_thread_stops_streaming_at_once(cell):
    c, arm = cell
    traj = ramp(HOME, np.array([0.5, 0, 0, 0, 0, 0]), 2.0)
    started = threading.Event()
    c.on_servo = lambda n: started.set() if n == 20 else None
    t, box = run_in_thread(lambda: arm.execute(traj))
    assert started.wait(2.0)
    t0 = time.monotonic()
    arm.stop()
    stop_call_s = time.monotonic() - t0
    t.join(2.0)
    assert not t.is_alive()
    assert stop_call_s < 0.2  # waits at most 50 ms for the loop's acknowledgement
    assert isinstance(box.get("error"), ArmFault) and "stopped on request" in str(box["error"])
    names = [n for n, _ in c.log]
    last_servo = max(i for i, n in enumerate(names) if n == "servoJ")
    assert "servoStop" in names[last_servo:]
    n_servo = c.servo_count
    time.sleep(0.05)
    assert c.servo_count == n_servo  # nothing streams after the stop
    assert np.abs(arm.joint_positions() - traj.q[-1]).max() > 0.1  # stopped well short of the goal


def test_stop_falls_back_to_dashboard_when_the_loop_is_stuck_in_a_vendor_call(cell):
    c, arm = cell
    stuck = threading.Event()

    def hang(n):
        if n == 10:
            stuck.set()
            time.sleep(0.5)  # e.g. ur_rtde reconnecting inside servoJ
    c.on_servo = hang
    t, box = run_in_thread(lambda: arm.execute(ramp(HOME, np.array([0.3, 0, 0, 0, 0, 0]), 1.0)))
    assert stuck.wait(2.0)
    t0 = time.monotonic()
    arm.stop()
    assert time.monotonic() - t0 < 0.2  # never blocks on the stuck call
    deadline = time.monotonic() + 1.0
    while "dashboard.stop" not in [n for n, _ in c.log] and time.monotonic() < deadline:
        time.sleep(0.01)
    assert "dashboard.stop" in [n for n, _ in c.log]
    t.join(2.0)
    assert isinstance(box.get("error"), ArmFault)


def test_stop_never_raises_and_is_quick_when_idle_or_disconnected():
    arm = UrArm(ArmConfig(driver="ur", host="nowhere"), sdk=fake_sdk(), probe=None)
    t0 = time.monotonic()
    arm.stop()
    arm.close()
    arm.close()
    assert time.monotonic() - t0 < 0.1
    assert arm.status() is ArmStatus.DISCONNECTED


# --- stale data and lost connections --------------------------------------------------------


def test_stalled_timestamp_is_stale_state(cell):
    c, arm = cell
    c.stall()  # isConnected() stays True; only the timestamp freezes
    arm.joint_state()  # the driver sees the frozen value once (still fresh: it may just have changed)
    time.sleep(0.15)
    with pytest.raises(StaleState):
        arm.joint_state()
    assert arm.status() is ArmStatus.DISCONNECTED


def test_stall_during_move_stops_streaming(cell):
    c, arm = cell
    c.on_servo = lambda n: c.stall() if n == 10 else None
    with pytest.raises(StaleState):
        arm.execute(ramp(HOME, np.array([0.3, 0, 0, 0, 0, 0]), 1.0))
    assert c.servo_count < 10 + int(0.1 / 0.002) + 5  # stopped within the staleness limit
    assert c.log[-1][0] == "servoStop"


def test_a_move_that_ends_disconnected_stays_disconnected_until_connect(cell):
    """ur_rtde reconnects by itself in the background: the status must not turn OK behind the
    cell's back between the fault and the operator's resume (the flaky drop test's race)."""
    c, arm = cell
    c.on_servo = lambda n: c.stall() if n == 10 else None
    with pytest.raises(StaleState):
        arm.execute(ramp(HOME, np.array([0.3, 0, 0, 0, 0, 0]), 1.0))
    c.on_servo = None
    with c.lock:
        c.frozen_ts = None  # the stream is back (ur_rtde reconnected by itself)
    time.sleep(0.05)
    assert arm.status() is ArmStatus.DISCONNECTED and "during a move" in arm.status_reason
    with pytest.raises(ArmDisconnected, match="lost earlier"):
        arm.execute(ramp(arm.joint_positions(), np.full(6, 0.01), 0.2))
    arm.connect()  # the operator's resume
    assert arm.status() is ArmStatus.OK


def test_dropped_receive_keeps_last_values_but_driver_refuses(cell):
    c, arm = cell
    c.drop()
    with pytest.raises(ArmDisconnected):
        arm.joint_positions()
    assert arm.status() is ArmStatus.DISCONNECTED


def test_reconnect_and_resend_never_replays_a_move(cell):
    c, arm = cell
    c.drop_on_send = 30  # the 30th servoJ hits a socket error; ur_rtde reconnects and sends it again
    traj = ramp(HOME, np.array([0.3, 0, 0, 0, 0, 0]), 1.0)
    with pytest.raises(ArmDisconnected, match="reconnected"):
        arm.execute(traj)
    names = [n for n, _ in c.log]
    i = names.index("control.reconnect")
    after = c.log[i + 1:]
    # the only motion command after the reconnect is ur_rtde's own resend of that one setpoint,
    # which lies one step along the checked path; the driver sent nothing more
    assert [n for n, _ in after if n == "servoJ"] == ["servoJ"]
    assert after[0][0] == "servoJ"
    np.testing.assert_allclose(after[0][1][0], traj.q[29], atol=1e-12)
    # and nothing moves again on this connection, even if asked
    n_log = len(c.log)
    with pytest.raises(ArmDisconnected, match="lost earlier"):
        arm.execute(ramp(arm.joint_positions(), np.full(6, 0.01), 0.2))
    assert [n for n, _ in c.log[n_log:] if n == "servoJ"] == []
    assert arm.status() is ArmStatus.DISCONNECTED
    # a fresh connect (the operator's resume) clears it
    arm.connect()
    arm.execute(ramp(arm.joint_positions(), np.full(6, 0.01), 0.2))


def test_no_send_while_control_connection_is_down(cell):
    c, arm = cell
    c.on_servo = lambda n: setattr(c, "connected", False) if n == 5 else None
    with pytest.raises(ArmDisconnected):
        arm.execute(ramp(HOME, np.array([0.2, 0, 0, 0, 0, 0]), 0.5))
    assert c.servo_count == 5


# --- protective stop ------------------------------------------------------------------------


def test_protective_stop_is_typed_and_holds_until_the_operator_clears_it(cell):
    c, arm = cell
    c.on_servo = lambda n: c.protective_stop() if n == 15 else None
    with pytest.raises(ProtectiveStop):
        arm.execute(ramp(HOME, np.array([0.3, 0, 0, 0, 0, 0]), 0.5))
    assert c.servo_count == 15
    assert arm.status() is ArmStatus.PROTECTIVE_STOP
    c.on_servo = None
    q = arm.joint_positions()
    for attempt in (lambda: arm.execute(ramp(q, np.full(6, 0.01), 0.2)), arm.recover):
        with pytest.raises(ProtectiveStop, match="pendant"):  # refused while stopped: nothing sent
            attempt()
    assert c.servo_count == 15 and ("reuploadScript", ()) not in c.log
    c.operator_clears_protective_stop()
    assert arm.status() is ArmStatus.OK
    arm.execute(ramp(q, np.full(6, 0.01), 0.2))  # the cell's resume: the script is re-uploaded first
    names = [n for n, _ in c.log]
    assert "reuploadScript" in names and names.index("reuploadScript") < len(names) - names[::-1].index("servoJ")
    assert c.unlock_calls == 0  # software never unlocks a protective stop


def test_servoj_false_with_script_stopped_is_a_fault(cell):
    c, arm = cell
    c.on_servo = lambda n: setattr(c, "program_running", False) if n == 3 else None
    with pytest.raises(ArmFault, match="script is not running"):
        arm.execute(ramp(HOME, np.array([0.2, 0, 0, 0, 0, 0]), 0.2))


# --- connect failures -----------------------------------------------------------------------


def test_probe_refuses_unreachable_controller_quickly(monkeypatch):
    with socket.socket() as s:  # a free port with nothing listening
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setattr(ur, "RTDE_PORT", port)
    t0 = time.monotonic()
    with pytest.raises(ArmDisconnected, match="does not answer on RTDE port"):
        probe_controller("127.0.0.1", 0.5)
    assert time.monotonic() - t0 < 1.0


def test_probe_times_out_on_a_silent_listener(monkeypatch):
    """A port that accepts but never answers (a hung controller) must not hang the connect."""
    with socket.create_server(("127.0.0.1", 0)) as srv:
        monkeypatch.setattr(ur, "RTDE_PORT", srv.getsockname()[1])
        t0 = time.monotonic()
        with pytest.raises(ArmDisconnected, match="no answer within"):
            probe_controller("127.0.0.1", 0.3)
        assert time.monotonic() - t0 < 1.5


def test_not_in_remote_control_says_so_and_releases_everything():
    host = f"fake-ur-{next(_ids)}"
    c = FAKES[host] = FakeController()
    c.remote_control = False
    arm = UrArm(ArmConfig(driver="ur", host=host), sdk=fake_sdk(), probe=fake_probe())
    with pytest.raises(RemoteControlRequired, match="local mode") as err:
        arm.connect()
    assert "Remote Control" in err.value.hint  # what to do on the pendant
    assert "receive.disconnect" in [n for n, _ in c.log]
    assert not arm.is_connected


def test_close_stops_the_control_script_on_the_controller(cell):
    c, arm = cell
    arm.close()
    names = [n for n, _ in c.log]
    assert "stopScript" in names and names.index("stopScript") < names.index("control.disconnect")
    assert not c.program_running


def test_upper_range_registers_is_passed_to_ur_rtde_as_its_flag():
    import rtde_control

    real = rtde_control.RTDEControlInterface
    assert ur.FLAG_UPLOAD_SCRIPT == int(real.FLAG_UPLOAD_SCRIPT)
    assert ur.FLAG_UPPER_RANGE_REGISTERS == int(real.FLAG_UPPER_RANGE_REGISTERS)
    flags = {}
    for upper in (False, True):
        host = f"fake-ur-{next(_ids)}"
        FAKES[host] = FakeController()
        arm = UrArm(ArmConfig(driver="ur", host=host, upper_range_registers=upper), sdk=fake_sdk(),
                    probe=fake_probe())
        arm.connect()
        flags[upper] = arm._ctrl.flags
        arm.close()
    assert flags == {False: 1, True: 1 | 8}


@pytest.mark.parametrize("message, fault, words", [
    ("ur_rtde: Please enable remote control on the robot!", RemoteControlRequired, "Remote Control"),
    ("One of the RTDE input registers are already in use! Currently you must disable the EtherNet/IP adapter, "
     "PROFINET or any MODBUS unit configured on the robot. This might change in the future.", RegistersInUse,
     "upper_range_registers"),
    ("ur_rtde: Failed to start control script, before timeout of 5 seconds", ArmFault, "popup"),
])
def test_control_setup_errors_become_typed_faults_that_say_what_to_do(message, fault, words):
    err = ur.control_setup_fault("192.168.1.10", RuntimeError(message), robot_mode=7)
    assert type(err) is fault and words in str(err) and "192.168.1.10" in str(err)
    powered_off = ur.control_setup_fault("h", RuntimeError("ur_rtde: Failed to start control script, before "
                                                           "timeout of 5 seconds"), robot_mode=3)
    assert isinstance(powered_off, ArmPoweredOff) and "POWER_OFF" in str(powered_off) and "START" in str(powered_off)


def test_cb3_at_500hz_is_refused_with_the_fix():
    host = f"fake-ur-{next(_ids)}"
    FAKES[host] = FakeController(version=(3, 15, 0, 0))
    arm = UrArm(ArmConfig(driver="ur", host=host, frequency_hz=500), sdk=fake_sdk(), probe=fake_probe())
    with pytest.raises(ArmFault, match="frequency_hz: 125"):
        arm.connect()


def test_refused_set_tcp_fails_connect_and_cleans_up():
    host = f"fake-ur-{next(_ids)}"
    c = FAKES[host] = FakeController()
    c.accept_set_tcp = False
    arm = UrArm(ArmConfig(driver="ur", host=host), sdk=fake_sdk(), probe=fake_probe())
    with pytest.raises(ArmFault, match="setTcp"):
        arm.connect()
    names = [n for n, _ in c.log]
    assert "control.disconnect" in names and "receive.disconnect" in names


def test_a_stopped_control_script_is_reuploaded_before_the_next_move(cell):
    c, arm = cell
    c.program_running = False  # e.g. stopped from the pendant or by the dashboard fallback
    arm.execute(ramp(HOME, np.full(6, 0.01), 0.2))
    names = [n for n, _ in c.log]
    assert names.index("reuploadScript") < names.index("servoJ")


def test_script_that_cannot_be_reuploaded_is_a_fault_and_sends_no_motion(cell, monkeypatch):
    c, arm = cell
    c.program_running = False
    monkeypatch.setattr(FakeRTDEControlInterface, "reuploadScript", lambda self: False)
    with pytest.raises(ArmFault, match="could not be re-uploaded"):
        arm.execute(ramp(HOME, np.full(6, 0.01), 0.2))
    assert c.motion_commands() == []


def test_an_arm_that_stops_following_the_setpoints_is_a_fault(cell):
    c, arm = cell
    c.on_servo = lambda n: setattr(c, "following", False) if n == 100 else None  # e.g. speed slider to 0
    traj = ramp(HOME, np.array([0.5, 0, 0, 0, 0, 0]), 1.5)
    with pytest.raises(ArmFault, match="not following"):
        arm.execute(traj)
    assert c.servo_count < 500  # caught long before the plan's 750 samples
    assert c.log[-1][0] == "servoStop"
