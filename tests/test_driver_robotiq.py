"""The Robotiq driver through a pty pair with a thread playing the gripper's register map
(tests/contract/robotiq_emulator.py): frames at the Modbus boundary, activation, grip with an
object, fault register, CRC errors, a silent device, an unplug and a busy port — each a typed
GripperFault."""

from __future__ import annotations

import struct
import time

import pytest
from contract.robotiq_emulator import RobotiqEmulator

from fitngp.drivers.base import GripperFault
from fitngp.drivers.config import GripperConfig
from fitngp.drivers.robotiq import (
    GripperCrcError,
    GripperDisconnected,
    GripperRegisterFault,
    GripperTimeout,
    RobotiqGripper,
    crc16_modbus,
    with_crc,
)


@pytest.fixture
def emu():
    e = RobotiqEmulator()
    yield e
    e.close()


def make(emu: RobotiqEmulator, **kw) -> RobotiqGripper:
    # no keep-alive here: these tests count the frames on the line (tests/contract covers the keep-alive)
    cfg = GripperConfig(driver="robotiq", port=emu.port, timeout_s=kw.pop("timeout_s", 0.2),
                        move_timeout_s=1.0, activation_timeout_s=1.0, keepalive_s=kw.pop("keepalive_s", 0), **kw)
    return RobotiqGripper(cfg)


@pytest.fixture
def gripper(emu):
    g = make(emu)
    g.connect()
    yield g
    g.close()


def test_crc_matches_robotiqs_published_frames():
    # activation request and status read from Robotiq's manual (slave 9)
    assert with_crc(bytes.fromhex("091003E8000306000000000000")).hex() == "091003e80003060000000000007330"
    assert with_crc(bytes.fromhex("090307D00001")).hex() == "090307d0000185cf"
    assert crc16_modbus(bytes.fromhex("090307D0000185CF")) == 0


def test_activate_writes_reset_then_ract_and_polls_status_with_fc04(emu, gripper):
    emu.requests.clear()
    gripper.activate()
    writes = [r for r in emu.requests if r[1] == 0x10]
    assert [w[:7].hex() for w in writes[:2]] == ["091003e8000306"] * 2
    assert writes[0][7:13] == bytes(6)  # rACT = 0: reset
    assert writes[1][7:13] == bytes([0x01, 0, 0, 0, 0, 0])  # rACT = 1
    reads = [r for r in emu.requests if r[1] == 0x04]
    assert reads and all(r[:6] == bytes.fromhex("090407d00003") for r in reads)
    st = gripper.status()
    assert st.ready and st.sta == 3 and st.fault == 0


def test_grip_sends_position_speed_force_and_waits_for_the_fingers(emu, gripper):
    gripper.activate()
    emu.requests.clear()
    gripper.grip(position=1.0, speed=0.5, force=0.25)
    write = next(r for r in emu.requests if r[1] == 0x10)
    assert write[7:13] == bytes([0x09, 0, 0, 255, 128, 64])  # rACT|rGTO, rPR, rSP, rFR
    st = gripper.status()
    # a real 2F-85 closes to ~228 without an object (rPR 255 is beyond its travel) and opens to ~13
    assert st.position == emu.closed_limit == 228 and st.obj == 3 and not st.object_detected
    closed = gripper.opening_m(st)
    gripper.open()
    st = gripper.status()
    assert st.position == emu.open_limit == 13 and st.obj == 3
    assert gripper.opening_m(st) > 0.075 > 0.015 > closed


def test_grip_on_an_object_reports_contact(emu, gripper):
    gripper.activate()
    emu.object_at = 120
    st = gripper.move(1.0, 1.0, 0.5)
    assert st.object_detected and st.obj == 2 and st.position == 120


def test_move_before_activation_is_refused(emu, gripper):
    with pytest.raises(GripperFault, match="activate"):
        gripper.grip()
    assert not [r for r in emu.requests if r[1] == 0x10]  # nothing written


def test_fault_register_is_a_typed_fault(emu, gripper):
    gripper.activate()
    emu.fault = 0x0E
    with pytest.raises(GripperRegisterFault) as err:
        gripper.grip()
    assert err.value.code == 0x0E and "overcurrent" in str(err.value)


def test_bad_crc_in_the_reply_is_a_crc_error(emu, gripper):
    emu.mode = "bad_crc"
    with pytest.raises(GripperCrcError):
        gripper.status()
    emu.mode = "normal"
    gripper.status()  # the link recovers


def test_modbus_exception_reply_is_a_fault(emu, gripper):
    emu.mode = "exception"
    with pytest.raises(GripperFault, match="exception 2"):
        gripper.status()


def test_silent_device_times_out_within_the_timeout(emu, gripper):
    emu.mode = "silent"
    t0 = time.monotonic()
    with pytest.raises(GripperTimeout, match="no complete answer"):
        gripper.status()
    assert time.monotonic() - t0 < 0.2 * 2 + 0.2


def test_silent_device_at_connect_is_a_timeout_and_releases_the_port(emu):
    emu.mode = "silent"
    g = make(emu)
    with pytest.raises(GripperTimeout):
        g.connect()
    assert not g.is_connected
    emu.mode = "normal"
    g.connect()  # the port was released: it opens again
    g.close()


def test_unplug_is_disconnected(emu, gripper):
    gripper.activate()
    emu.unplug()
    with pytest.raises(GripperDisconnected):
        gripper.status()
    assert not gripper.is_connected
    with pytest.raises(GripperDisconnected):
        gripper.status()


def test_port_is_opened_exclusively(emu, gripper):
    other = make(emu)
    with pytest.raises(GripperDisconnected, match="another program"):
        other.connect()


def test_missing_port_is_a_clear_fault():
    g = RobotiqGripper(GripperConfig(driver="robotiq", port="/dev/does-not-exist-fitngp"))
    t0 = time.monotonic()
    with pytest.raises(GripperDisconnected, match="cannot open"):
        g.connect()
    assert time.monotonic() - t0 < 0.5


def test_request_frames_are_well_formed(emu, gripper):
    emu.requests.clear()
    gripper.status()
    (req,) = emu.requests
    assert struct.unpack(">BBHH", req[:6]) == (9, 0x04, 0x07D0, 3) and crc16_modbus(req) == 0


def test_a_socket_url_that_does_not_answer_names_the_tool_communication_interface():
    import socket

    with socket.socket() as s:  # a free port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    g = RobotiqGripper(GripperConfig(driver="robotiq", port=f"socket://127.0.0.1:{port}"))
    with pytest.raises(GripperDisconnected, match="tool communication interface"):
        g.connect()
    assert not g.is_connected


def test_urcap_driver_needs_a_host():
    from fitngp.options import ConfigError, build

    with pytest.raises(ConfigError, match="urcap_host"):
        build(GripperConfig, {"driver": "robotiq_urcap"}, None, ("gripper",))
