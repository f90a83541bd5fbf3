"""The ``Gripper`` contract: what every gripper driver does, whatever is behind it.

Runs against the simulated gripper, and against the Robotiq drivers over every transport a
customer's cell has, each against a gripper that is not the driver's own idea of one:

* ``modbus-emulator-pty``: our Modbus RTU emulator on a pty (tests/contract/robotiq_emulator.py);
* ``modbus-pymodbus-pty``: pymodbus's RTU server on the far end of a pty pair (a null-modem
  cable): its own framing, CRC and request decoding;
* ``modbus-pymodbus-socket``: the same server behind a TCP bridge, opened as ``socket://`` — an
  e-Series arm's tool communication interface forwarded to a TCP port on the controller;
* ``urcap-socket``: the Robotiq URCap's text protocol on a loopback TCP server.

Behind each is the same physical gripper (tests/contract/robotiq_model.py): travel limits
13 / 228, an activation stroke, the 1 s communication watchdog (fault 0x09), motions that start
only on a new request. The tests that need that model run on the Robotiq transports only.

On hardware: ``FITNGP_ROBOTIQ=/dev/ttyUSB0`` (or ``socket://CONTROLLER:54321``, or
``urcap://CONTROLLER``) runs the protocol tests on a real gripper — its fingers MOVE: keep clear.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import pytest

from contract.robotiq_model import GripperModel
from fitngp.drivers.base import Gripper, GripperFault
from fitngp.drivers.config import GripperConfig
from fitngp.drivers.robotiq import GripperDisconnected, GripperRegisterFault


@dataclass
class Rig:
    gripper: object
    model: GripperModel | None = None
    drop: Callable[[], None] | None = None
    """Pull the link (the cable, the controller's socket); every Robotiq rig has one."""
    cleanups: list[Callable[[], None]] = field(default_factory=list)
    urcap: bool = False

    def close(self) -> None:
        self.gripper.close()
        for c in reversed(self.cleanups):
            c()


def _cfg(**kw) -> GripperConfig:
    base = dict(driver="robotiq", timeout_s=0.5, move_timeout_s=2.0, activation_timeout_s=2.0)
    base.update(kw)
    return GripperConfig(**base)


ROBOTIQ_HW = os.environ.get("FITNGP_ROBOTIQ", "")


def _sim(**_) -> Rig:
    from fitngp.cell.drivers import SimGripper

    return Rig(SimGripper())


def _hardware(**_) -> Rig:
    from fitngp.drivers.factory import make_gripper

    if ROBOTIQ_HW.startswith("urcap://"):
        cfg = GripperConfig(driver="robotiq_urcap", urcap_host=ROBOTIQ_HW[len("urcap://"):])
    else:
        cfg = GripperConfig(driver="robotiq", port=ROBOTIQ_HW)
    return Rig(make_gripper(cfg))


def _emulator(model_kw: dict, **kw) -> Rig:
    from contract.robotiq_emulator import RobotiqEmulator
    from fitngp.drivers.robotiq import RobotiqGripper

    emu = RobotiqEmulator(**model_kw)
    return Rig(RobotiqGripper(_cfg(port=emu.port, **kw)), emu, emu.unplug, [emu.close])


def _pymodbus_pty(model_kw: dict, **kw) -> Rig:
    from contract.robotiq_servers import PtyPair, PymodbusGripper
    from fitngp.drivers.robotiq import RobotiqGripper

    pair = PtyPair()
    model = GripperModel(**model_kw)
    server = PymodbusGripper(pair.b, model)
    return Rig(RobotiqGripper(_cfg(port=pair.a, **kw)), model, pair.unplug, [pair.close, server.close])


def _pymodbus_socket(model_kw: dict, **kw) -> Rig:
    from contract.robotiq_servers import PymodbusGripper, TcpBridge
    from fitngp.drivers.robotiq import RobotiqGripper

    bridge = TcpBridge()
    model = GripperModel(**model_kw)
    server = PymodbusGripper(bridge.device, model)
    return Rig(RobotiqGripper(_cfg(port=bridge.url, **kw)), model, bridge.drop, [bridge.close, server.close])


def _urcap(model_kw: dict, **kw) -> Rig:
    from contract.robotiq_servers import UrcapServer
    from fitngp.drivers.robotiq_urcap import RobotiqUrcapGripper

    model = GripperModel(**model_kw)
    server = UrcapServer(model)
    cfg = _cfg(driver="robotiq_urcap", urcap_host="127.0.0.1", urcap_port=server.port, **kw)
    return Rig(RobotiqUrcapGripper(cfg), model, server.drop, [server.close], urcap=True)


ROBOTIQ = [
    pytest.param(_emulator, id="modbus-emulator-pty"),
    pytest.param(_pymodbus_pty, id="modbus-pymodbus-pty"),
    pytest.param(_pymodbus_socket, id="modbus-pymodbus-socket"),
    pytest.param(_urcap, id="urcap-socket"),
]


@pytest.fixture
def make_rig():
    """``make_rig(factory, model_kw=..., **config)`` → a connected Rig, closed after the test."""
    rigs: list[Rig] = []

    def make(factory, model_kw: dict | None = None, **kw) -> Rig:
        rig = factory() if factory in (_sim, _hardware) else factory(dict(model_kw or {}), **kw)
        rigs.append(rig)
        rig.gripper.connect()
        return rig
    yield make
    for rig in rigs:
        rig.close()


@pytest.fixture(params=[pytest.param(_sim, id="sim"), *ROBOTIQ, pytest.param(_hardware, id="robotiq-hardware", marks=[
    pytest.mark.hardware,
    pytest.mark.skipif(not ROBOTIQ_HW, reason="set FITNGP_ROBOTIQ=<port, socket:// URL or urcap://host> to run "
                                              "on a real gripper")])])
def rig(request, make_rig) -> Rig:
    return make_rig(request.param)


@pytest.fixture(params=ROBOTIQ)
def robotiq(request, make_rig) -> Rig:
    return make_rig(request.param)


# --- every gripper ---------------------------------------------------------------------------


def test_implements_the_protocol(rig):
    assert isinstance(rig.gripper, Gripper)
    assert rig.gripper.is_connected


def test_activate_grip_open(rig):
    g = rig.gripper
    g.activate()
    g.grip(1.0, 1.0, 0.5)
    if rig.model is not None:  # a 2F-85 closes to ~228 without an object, not 255
        assert rig.model.position == rig.model.closed_limit and rig.model.obj == 3
    g.open()
    if rig.model is not None:
        assert rig.model.position == rig.model.open_limit


def test_close_is_idempotent(rig):
    rig.gripper.close()
    rig.gripper.close()
    assert not rig.gripper.is_connected


# --- the Robotiq drivers, each over its transport ---------------------------------------------


def test_activation_is_the_calibration_stroke(make_rig):
    for factory in (p.values[0] for p in ROBOTIQ):
        rig = make_rig(factory, model_kw={"activation_s": 0.4})
        t0 = time.monotonic()
        rig.gripper.activate()
        took = time.monotonic() - t0
        assert rig.model.sta == 3 and rig.model.fault == 0
        assert took >= 0.4 * 0.9, f"{factory.__name__}: activation returned after {took:.2f} s"


def test_grip_on_an_object_reports_contact(robotiq):
    g, model = robotiq.gripper, robotiq.model
    g.activate()
    model.object_at = 120
    st = g.move(1.0, 1.0, 0.5)
    assert st.object_detected and st.obj == 2 and st.position == 120 and st.position_request == 255


def test_the_same_request_again_waits_for_a_fresh_motion(robotiq):
    """Closed on an object, the object taken out, the same close again: the gripper starts a
    motion only on a new rGTO edge, and gOBJ still says 'contact' from the last one."""
    g, model = robotiq.gripper, robotiq.model
    g.activate()
    model.object_at = 120
    assert g.move(1.0).object_detected
    model.object_at = None
    motions = model.motions
    st = g.move(1.0)
    assert model.motions == motions + 1  # the driver made the gripper move again
    assert not st.object_detected and st.obj == 3 and st.position == model.closed_limit


def test_idle_keepalive_keeps_the_watchdog_from_tripping(robotiq):
    g, model = robotiq.gripper, robotiq.model
    g.activate()
    time.sleep(1.5)  # idle: between two scans
    assert model.fault == 0
    g.grip(0.5)
    assert model.fault == 0


def test_without_keepalive_fault_0x09_is_recovered_by_reactivating(make_rig):
    for factory in (p.values[0] for p in ROBOTIQ):
        rig = make_rig(factory, keepalive_s=0)
        g, model = rig.gripper, rig.model
        g.activate()
        time.sleep(1.3)
        if rig.urcap:  # the URCap polls the gripper itself: its watchdog never trips
            assert model.fault == 0
        else:
            assert g.status().fault == 0x09
        g.grip(1.0)
        assert model.fault == 0 and model.sta == 3 and model.position == model.closed_limit


def test_a_major_fault_is_typed_and_cleared_by_activation(robotiq):
    g, model = robotiq.gripper, robotiq.model
    g.activate()
    model.fault = 0x0E
    with pytest.raises(GripperRegisterFault) as err:
        g.grip()
    assert err.value.code == 0x0E and "overcurrent" in str(err.value)
    g.activate()
    g.grip()
    assert model.position == model.closed_limit


def test_over_temperature_says_to_let_it_cool(robotiq):
    g, model = robotiq.gripper, robotiq.model
    g.activate()
    model.fault = 0x08
    with pytest.raises(GripperRegisterFault, match="cool down"):
        g.grip()


def test_move_before_activation_is_refused(robotiq):
    with pytest.raises(GripperFault, match="activate"):
        robotiq.gripper.grip()
    assert robotiq.model.motions == 0


def test_a_pulled_link_is_disconnected(robotiq):
    robotiq.gripper.activate()
    robotiq.drop()
    with pytest.raises(GripperDisconnected) as err:
        for _ in range(3):  # a socket may take one exchange to notice
            robotiq.gripper.status()
            time.sleep(0.05)
    assert not robotiq.gripper.is_connected
    if "://" in str(getattr(robotiq.gripper.cfg, "port", "")) or robotiq.urcap:
        assert "network" in err.value.hint  # not "plug the USB adapter back in"
