"""Robotiq 2F-85 / 2F-140 adaptive gripper over Modbus RTU, with pyserial: on a USB–RS485
adapter (``/dev/ttyUSB0``) or, on the wrist of an e-Series arm, through the controller's tool
communication interface forwarded to a TCP port (``socket://CONTROLLER:54321``, opened with
``serial_for_url``). :class:`RobotiqBase` holds what every transport shares (activation, moves,
faults, the keep-alive); ``robotiq_urcap.py`` is the other transport, the Robotiq URCap's socket.

Register map (Robotiq 2F-85 & 2F-140 instruction manual, "Control"):

* Robot → gripper, 3 registers from ``0x03E8``, written with FC16 (preset multiple registers):
  byte 0 ACTION REQUEST (bit 0 ``rACT`` activate, bit 3 ``rGTO`` go to, bit 4 ``rATR``
  automatic release, bit 5 ``rARD`` release direction), bytes 1–2 reserved, byte 3 ``rPR``
  position request (0 open … 255 closed), byte 4 ``rSP`` speed, byte 5 ``rFR`` force.
* Gripper → robot, 3 registers from ``0x07D0``, read with FC04 (read input registers): byte 0
  GRIPPER STATUS (bit 0 ``gACT``, bit 3 ``gGTO``, bits 4–5 ``gSTA``, bits 6–7 ``gOBJ``), byte 1
  reserved, byte 2 FAULT STATUS (low nibble ``gFLT``, high nibble ``kFLT``), byte 3 ``gPR``
  (echo of the position request), byte 4 ``gPO`` position, byte 5 ``gCU`` current (×10 mA).

Frames are ``slave, function, data…, CRC-16/Modbus`` (polynomial 0xA001 reflected, initial
0xFFFF, low byte first). Every read and write has a timeout; the port is opened exclusively.
A Modbus slave stays silent on a request it cannot parse, so a silent device and a garbled
request both surface as :class:`GripperTimeout`; a reply whose CRC does not match is
:class:`GripperCrcError`; a vanished adapter is :class:`GripperDisconnected`.
"""

from __future__ import annotations

import abc
import contextlib
import logging
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from fitngp.drivers.base import GripperFault
from fitngp.drivers.config import GripperConfig

ACTION_REGISTER = 0x03E8
STATUS_REGISTER = 0x07D0
FC_READ_INPUT_REGISTERS = 0x04
FC_WRITE_MULTIPLE_REGISTERS = 0x10

rACT, rGTO = 0x01, 0x08

GSTA_RESET, GSTA_ACTIVATING, GSTA_ACTIVE = 0, 1, 3
GOBJ_MOVING, GOBJ_CONTACT_OPENING, GOBJ_CONTACT_CLOSING, GOBJ_AT_POSITION = 0, 1, 2, 3

FAULTS = {
    0x05: "action delayed: the activation (re-activation) must complete first",
    0x06: "action delayed: the activation must complete first",
    0x07: "the activation bit must be set before any action",
    0x08: "maximum operating temperature exceeded (≥ 85 °C): let it cool down",
    0x09: "no communication for at least 1 s",
    0x0A: "under minimum operating voltage: check the 24 V supply",
    0x0B: "automatic release in progress",
    0x0C: "internal fault: contact Robotiq support",
    0x0D: "activation fault: check that nothing blocks the fingers, then re-activate",
    0x0E: "overcurrent triggered",
    0x0F: "automatic release completed",
}
log = logging.getLogger(__name__)
STROKE_M = {"2f85": 0.085, "2f140": 0.140}


class GripperTimeout(GripperFault):
    """The gripper did not answer in time."""

    hint = "check the gripper's 24 V power, the RS-485 wiring, the baud rate and the slave id"


class GripperCrcError(GripperFault):
    """A reply arrived with a wrong CRC (noise on the RS-485 line)."""

    hint = "check the RS-485 cable, its shield and termination, then retry"


class GripperDisconnected(GripperFault):
    """The serial adapter is gone (unplugged) or the port cannot be opened."""

    hint = "plug the USB-RS485 adapter back in (check `ls /dev/ttyUSB*`), then reconnect"


class GripperRegisterFault(GripperFault):
    """The gripper's fault register (gFLT) reports a fault. ``code`` holds it."""

    hint = "clear the cause, then activate the gripper again"

    def __init__(self, code: int, message: str | None = None, hint: str | None = None):
        self.code = code
        super().__init__(message or f"gripper fault 0x{code:02X}: {FAULTS.get(code, 'unknown fault')}", hint)


def crc16_modbus(data: bytes) -> int:
    """CRC-16/Modbus of ``data`` (append it low byte first)."""
    crc = 0xFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def with_crc(frame: bytes) -> bytes:
    return frame + struct.pack("<H", crc16_modbus(frame))


@dataclass(frozen=True)
class GripperStatus:
    """The decoded status registers."""

    activated: bool
    """gACT: the activation bit echo."""
    going: bool
    """gGTO: moving to (or holding) the requested position."""
    sta: int
    """gSTA: 0 reset, 1 activating, 3 activation complete."""
    obj: int
    """gOBJ: 0 moving, 1 contact while opening, 2 contact while closing, 3 at position."""
    fault: int
    """gFLT (0 = none)."""
    position_request: int
    """gPR, 0…255."""
    position: int
    """gPO, 0 (open) … 255 (closed)."""
    current_ma: float
    """gCU × 10 mA."""

    @property
    def ready(self) -> bool:
        return self.activated and self.sta == GSTA_ACTIVE

    @property
    def object_detected(self) -> bool:
        return self.obj in (GOBJ_CONTACT_OPENING, GOBJ_CONTACT_CLOSING)

    @classmethod
    def decode(cls, regs: bytes) -> GripperStatus:
        s, _, flt, gpr, gpo, gcu = regs[:6]
        return cls(activated=bool(s & 0x01), going=bool(s & 0x08), sta=(s >> 4) & 0x03, obj=(s >> 6) & 0x03,
                   fault=flt & 0x0F, position_request=gpr, position=gpo, current_ma=gcu * 10.0)


def _link_errors(serial: Any) -> tuple[type[BaseException], ...]:
    """What a vanished adapter raises: pyserial's errors, OSError (EIO), and termios.error (not
    an OSError) from tcflush on a pty whose master is gone."""
    errors: tuple[type[BaseException], ...] = (serial.SerialException, OSError)
    try:
        import termios

        errors += (termios.error,)
    except ImportError:  # pragma: no cover - Windows
        pass
    return errors


def _to_byte(x: float, name: str) -> int:
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"{name} must be within 0…1, got {x}")
    return int(round(x * 255))


class RobotiqBase(abc.ABC):
    """What every Robotiq 2F transport shares: activation, moves, faults and the keep-alive.

    A subclass provides the transport: ``_open()`` / ``_close_transport()``, ``status()`` (the
    decoded status) and ``_write(action, position, speed, force)`` (the action request). Every
    call blocks at most the configured timeouts; thread-safe (one exchange at a time).

    Keep-alive: the gripper raises fault 0x09 ("no communication for at least 1 s") and stops
    obeying until it is re-activated when nothing asks it anything for a second, which an idle
    cell between two scans does. A daemon thread therefore reads the status whenever no exchange
    happened for ``keepalive_s``.
    """


    def __init__(self, cfg: GripperConfig):
        cfg.check()
        self.cfg = cfg
        self._lock = threading.Lock()
        self._last_exchange = 0.0
        self._keepalive: threading.Thread | None = None
        self._closing = threading.Event()

    # --- what a transport implements ---------------------------------------------------------

    @abc.abstractmethod
    def _open(self) -> None:
        """Open the transport (serial port, socket)."""

    @abc.abstractmethod
    def _close_transport(self) -> None:
        """Close the transport; never raises."""

    @property
    @abc.abstractmethod
    def is_connected(self) -> bool:
        """Whether the transport is open."""

    @abc.abstractmethod
    def status(self) -> GripperStatus:
        """Read and decode the status; never raises for a fault code (see ``fault``)."""

    @abc.abstractmethod
    def _write(self, action: int, position: int = 0, speed: int = 0, force: int = 0) -> None:
        """Send the action request (rACT/rGTO/rATR, position, speed, force)."""

    # --- lifecycle --------------------------------------------------------------------------

    def __enter__(self) -> RobotiqBase:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def connect(self) -> None:
        """Open the transport, read the status once (the gripper answers), start the keep-alive.
        Raises GripperDisconnected (port or host missing or busy) or GripperTimeout; on failure
        everything opened is released."""
        if self.is_connected:
            return
        self.close()  # a link lost earlier: its keep-alive ends before a new one starts
        self._open()
        try:
            self.status()
        except BaseException:
            self.close()
            raise
        self._closing.clear()
        if self.cfg.keepalive_s > 0:
            self._keepalive = threading.Thread(target=self._keepalive_loop, daemon=True, name="robotiq-keepalive")
            self._keepalive.start()

    def close(self) -> None:
        """Stop the keep-alive and release the transport (the fingers keep their position).
        Safe to call twice, from any thread; never raises."""
        self._closing.set()
        t, self._keepalive = self._keepalive, None
        if t is not None and t is not threading.current_thread():
            t.join(timeout=2.0)
        try:
            self._close_transport()
        except Exception as e:
            log.debug("closing the gripper's transport: %s", e)

    def _keepalive_loop(self) -> None:
        period = self.cfg.keepalive_s
        while not self._closing.wait(period / 2):
            if time.monotonic() - self._last_exchange < period:
                continue
            try:
                self.status()
            except GripperDisconnected as e:
                log.warning("gripper keep-alive: %s", e)
                return
            except GripperFault as e:  # the next command raises it again, with its context
                log.debug("gripper keep-alive: %s", e)

    # --- gripper ----------------------------------------------------------------------------

    def _raise_fault(self, st: GripperStatus) -> None:
        if st.fault in (0x05, 0x06, 0x07):
            raise GripperRegisterFault(st.fault, f"the gripper is not activated (fault 0x{st.fault:02X}): "
                                                 "call activate() first")
        if st.fault == 0x08:
            raise GripperRegisterFault(st.fault, "gripper fault 0x08: maximum operating temperature exceeded "
                                                 "(≥ 85 °C)", hint="let the gripper cool down, then activate it again")
        if st.fault:
            raise GripperRegisterFault(st.fault)

    def activate(self) -> None:
        """Reset, then activate (the fingers close and open once to calibrate). Blocks until
        gSTA = 3 or ``activation_timeout_s``; raises GripperFault. The reset clears a latched fault."""
        self._write(0)  # clear rACT: a reset
        deadline = time.monotonic() + self.cfg.activation_timeout_s
        while self.status().sta != GSTA_RESET and time.monotonic() < deadline:
            time.sleep(0.01)
        self._write(rACT)
        while True:
            st = self.status()
            if st.fault and st.fault not in (0x05, 0x06, 0x07):
                raise GripperRegisterFault(st.fault)
            if st.ready:
                return
            if time.monotonic() > deadline:
                raise GripperTimeout(f"the gripper did not finish activating within "
                                     f"{self.cfg.activation_timeout_s:g} s (gSTA {st.sta})",
                                     hint="check that nothing blocks the fingers, then retry")
            time.sleep(0.02)

    def move(self, position: float, speed: float = 1.0, force: float = 0.5) -> GripperStatus:
        """Go to ``position`` (0 open … 1 closed) at ``speed`` and ``force`` (0…1); block until
        the fingers stop (at the position or on an object) or ``move_timeout_s``. Returns the
        final status (``object_detected`` tells whether something is held).

        Fault 0x09 (the gripper heard nothing for a second: the keep-alive was off or the link
        stalled) is cleared by re-activating first, which the manual requires for it; activation
        moves the fingers, which this command is about to do anyway. Other faults raise.

        The gripper starts a motion on a rising edge of rGTO or a changed request: the same
        request again would start nothing and its gOBJ would still describe the last motion, so
        rGTO is cleared first (until gGTO reads 0) and only a status read after the new edge counts.
        """
        pr, sp, fr = _to_byte(position, "position"), _to_byte(speed, "speed"), _to_byte(force, "force")
        st = self.status()
        if st.fault == 0x09:
            log.warning("gripper fault 0x09 (no communication for 1 s): re-activating it")
            self.activate()
            st = self.status()
        self._raise_fault(st)
        if not st.ready:
            raise GripperFault("the gripper is not activated", hint="call activate() first")
        deadline = time.monotonic() + self.cfg.move_timeout_s
        if st.going:
            self._write(rACT, pr, sp, fr)  # rGTO = 0: the next write is a fresh edge
            while self.status().going:
                if time.monotonic() > deadline:
                    raise GripperTimeout("the gripper did not clear its go-to bit (gGTO)")
                time.sleep(0.005)
        self._write(rACT | rGTO, pr, sp, fr)
        while True:
            st = self.status()
            self._raise_fault(st)
            # gOBJ only describes THIS request once gGTO is set again and gPR echoes it
            if st.going and st.position_request == pr and st.obj != GOBJ_MOVING:
                return st
            if time.monotonic() > deadline:
                raise GripperTimeout(f"the fingers did not stop within {self.cfg.move_timeout_s:g} s "
                                     f"(position {st.position}/255, request {pr})")
            time.sleep(0.01)

    def open(self) -> None:
        """Open fully at full speed; blocks until done; raises GripperFault."""
        self.move(0.0, speed=1.0, force=self.cfg.default_force)

    def grip(self, position: float = 1.0, speed: float = 1.0, force: float = 0.5) -> None:
        """Close to ``position`` (0 open … 1 closed) at ``speed``/``force`` (0…1); blocks until
        the fingers stop; raises GripperFault."""
        self.move(position, speed, force)

    def opening_m(self, st: GripperStatus | None = None) -> float:
        """Approximate finger opening, m (gPO is linear in the stroke to within a few mm; a real
        2F-85 reads about 13 fully open and 228 fully closed, not 0 and 255)."""
        st = st or self.status()
        return STROKE_M[self.cfg.model] * (1.0 - st.position / 255.0)


class RobotiqGripper(RobotiqBase):
    """A Robotiq 2F-85 / 2F-140 over Modbus RTU. Implements ``Gripper``.

    ``cfg.port`` is a serial device (``/dev/ttyUSB0``: a USB-RS485 adapter) or a pyserial URL
    (``socket://CONTROLLER:54321``: an e-Series arm's tool communication interface forwarded to a
    TCP port on the controller), opened with ``serial.serial_for_url`` (``serial.Serial`` refuses
    URLs). ``serial_factory(port, baudrate, timeout, write_timeout)`` replaces the opening (tests).
    """


    def __init__(self, cfg: GripperConfig, serial_factory: Callable[..., Any] | None = None):
        super().__init__(cfg)
        self._factory = serial_factory
        self._ser: Any = None

    @property
    def is_connected(self) -> bool:
        return self._ser is not None and bool(getattr(self._ser, "is_open", False))

    def _open(self) -> None:
        import serial  # pyserial, only for this driver

        cfg = self.cfg
        url = "://" in cfg.port
        try:
            if self._factory is not None:
                self._ser = self._factory(cfg.port, cfg.baudrate, cfg.timeout_s, cfg.timeout_s)
            else:
                self._ser = serial.serial_for_url(cfg.port, baudrate=cfg.baudrate, bytesize=8, parity="N",
                                                  stopbits=1, timeout=cfg.timeout_s, write_timeout=cfg.timeout_s,
                                                  exclusive=True)
        except (serial.SerialException, OSError, ValueError) as e:
            self._ser = None
            busy = "lock" in str(e).lower() or "busy" in str(e).lower()
            if busy:
                hint = "another program holds the port: close it"
            elif url:
                hint = ("check the controller's address and that the tool communication interface is enabled "
                        "(Installation → General → Tool I/O, 115200 8N1) and forwarded to that TCP port")
            else:
                hint = None
            raise GripperDisconnected(f"cannot open the gripper's port {cfg.port}: {e}", hint=hint) from e

    def _close_transport(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            ser.close()

    # --- Modbus RTU -------------------------------------------------------------------------

    def _exchange(self, request: bytes, reply_len: int) -> bytes:
        """Send ``request`` (CRC appended here); return the verified reply without its CRC."""
        import serial

        ser = self._ser
        if ser is None:
            raise GripperDisconnected("the gripper is not connected", hint="connect first")
        slave = request[0]
        fc = request[1]
        with self._lock:
            try:
                ser.reset_input_buffer()  # drop the tail of an earlier, timed-out reply
                ser.write(with_crc(request))
                ser.flush()
                reply = ser.read(2)
                if len(reply) == 2:
                    more = 3 if reply[1] == (fc | 0x80) else reply_len - 2  # an exception reply is 5 bytes
                    reply += ser.read(more)
            except serial.SerialTimeoutException as e:
                raise GripperTimeout(f"writing to the gripper on {self.cfg.port} timed out "
                                     f"after {self.cfg.timeout_s:g} s") from e
            except _link_errors(serial) as e:
                self._ser = None  # the keep-alive ends on its own (it never joins itself or this call)
                self._closing.set()
                with contextlib.suppress(Exception):
                    ser.close()
                hint = ("check the network and that the controller still forwards its tool communication interface, "
                        "then reconnect") if "://" in self.cfg.port else None
                raise GripperDisconnected(f"the link to the gripper on {self.cfg.port} is lost: {e}", hint=hint) from e
            finally:
                self._last_exchange = time.monotonic()
        expected = 5 if len(reply) >= 2 and reply[1] == (fc | 0x80) else reply_len
        if len(reply) < expected:
            raise GripperTimeout(f"no complete answer from the gripper (slave {slave}) within "
                                 f"{self.cfg.timeout_s:g} s: got {len(reply)} of {expected} bytes")
        if crc16_modbus(reply) != 0:
            raise GripperCrcError(f"the gripper's reply failed its CRC check: {reply.hex(' ')}")
        if reply[0] != slave or reply[1] not in (fc, fc | 0x80):
            raise GripperFault(f"unexpected reply {reply.hex(' ')} to function {fc:#04x} for slave {slave}")
        if reply[1] == (fc | 0x80):
            raise GripperFault(f"the gripper refused function {fc:#04x} with Modbus exception {reply[2]}",
                               hint="check the slave id and the register map")
        return reply[:-2]

    def read_status_registers(self) -> bytes:
        """FC04 at 0x07D0, 3 registers → the 6 status bytes."""
        req = struct.pack(">BBHH", self.cfg.slave_id, FC_READ_INPUT_REGISTERS, STATUS_REGISTER, 3)
        reply = self._exchange(req, 3 + 6 + 2)
        if reply[2] != 6:
            raise GripperFault(f"the gripper returned {reply[2]} status bytes, expected 6")
        return reply[3:9]

    def write_action_registers(self, action: int, position: int = 0, speed: int = 0, force: int = 0) -> None:
        """FC16 at 0x03E8, 3 registers: [action, 0, 0, rPR, rSP, rFR]."""
        data = bytes([action, 0, 0, position, speed, force])
        req = struct.pack(">BBHHB", self.cfg.slave_id, FC_WRITE_MULTIPLE_REGISTERS, ACTION_REGISTER, 3, 6) + data
        reply = self._exchange(req, 8)
        if struct.unpack(">HH", reply[2:6]) != (ACTION_REGISTER, 3):
            raise GripperFault(f"the gripper acknowledged the wrong registers: {reply.hex(' ')}")

    def _write(self, action: int, position: int = 0, speed: int = 0, force: int = 0) -> None:
        self.write_action_registers(action, position, speed, force)

    def status(self) -> GripperStatus:
        """Read and decode the status registers; never raises for a fault code (see ``fault``)."""
        return GripperStatus.decode(self.read_status_registers())
