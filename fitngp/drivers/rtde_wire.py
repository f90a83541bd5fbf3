"""The RTDE wire protocol (Universal Robots' public "Real-Time Data Exchange" guide), in plain Python.

Two uses, both with a timeout on every socket operation:

* :func:`probe_rtde` — the UR driver's pre-flight check. ur_rtde's constructors hold the GIL
  and never time out (HARDWARE.md); ``RTDEReceiveInterface`` even waits forever for its first
  data package. So before handing the host to ur_rtde, the driver walks the same handshake
  itself — request protocol version 2, get the controller version, set up outputs, start,
  receive one data package — and only a controller that completes it is given to ur_rtde.
* :class:`RtdeServer` — a minimal controller-side implementation of the same handshake that
  streams data packages of a settable state. Tests run it in another process (the GIL) so that
  ur_rtde's own ``RTDEReceiveInterface`` connects to it; ``python -m fitngp.drivers.rtde_wire``
  runs it from the command line and takes commands on stdin (see :func:`main`).
* :class:`UrControllerServer` — the same plus what ur_rtde's ``RTDEControlInterface`` needs
  (dashboard, script port, its control script's command handshake), so the whole UR driver runs
  on loopback through real ur_rtde.

Every package is ``uint16 size (header included), uint8 type, payload``, big-endian.
"""

from __future__ import annotations

import argparse
import json
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass

# package types
REQUEST_PROTOCOL_VERSION = 86  # 'V'
GET_URCONTROL_VERSION = 118  # 'v'
TEXT_MESSAGE = 77  # 'M'
DATA_PACKAGE = 85  # 'U'
CONTROL_PACKAGE_SETUP_OUTPUTS = 79  # 'O'
CONTROL_PACKAGE_SETUP_INPUTS = 73  # 'I'
CONTROL_PACKAGE_START = 83  # 'S'
CONTROL_PACKAGE_PAUSE = 80  # 'P'

HEADER = struct.Struct(">HB")

# RTDE field types and their struct codes
TYPE_CODES = {
    "BOOL": "?", "UINT8": "B", "UINT32": "I", "UINT64": "Q", "INT32": "i", "DOUBLE": "d",
    "VECTOR3D": "3d", "VECTOR6D": "6d", "VECTOR6INT32": "6i", "VECTOR6UINT32": "6I",
}

# Output variables of the controller (RTDE guide, "Controller output"): the ones the UR driver
# reads plus the rest of ur_rtde's default list, so a client asking for its defaults is served.
OUTPUT_TYPES = {
    "timestamp": "DOUBLE", "target_q": "VECTOR6D", "target_qd": "VECTOR6D", "target_qdd": "VECTOR6D",
    "target_current": "VECTOR6D", "target_moment": "VECTOR6D", "actual_q": "VECTOR6D", "actual_qd": "VECTOR6D",
    "actual_current": "VECTOR6D", "joint_control_output": "VECTOR6D", "actual_TCP_pose": "VECTOR6D",
    "actual_TCP_speed": "VECTOR6D", "actual_TCP_force": "VECTOR6D", "target_TCP_pose": "VECTOR6D",
    "target_TCP_speed": "VECTOR6D", "actual_digital_input_bits": "UINT64", "joint_temperatures": "VECTOR6D",
    "actual_execution_time": "DOUBLE", "robot_mode": "INT32", "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32", "safety_status": "INT32", "actual_tool_accelerometer": "VECTOR3D",
    "speed_scaling": "DOUBLE", "target_speed_fraction": "DOUBLE", "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE", "actual_robot_voltage": "DOUBLE", "actual_robot_current": "DOUBLE",
    "actual_joint_voltage": "VECTOR6D", "actual_digital_output_bits": "UINT64", "runtime_state": "UINT32",
    "robot_status_bits": "UINT32", "safety_status_bits": "UINT32", "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE", "standard_analog_output0": "DOUBLE", "standard_analog_output1": "DOUBLE",
    "analog_io_types": "UINT32", "io_current": "DOUBLE", "tool_mode": "UINT32",
    "tool_analog_input_types": "UINT32", "tool_analog_input0": "DOUBLE", "tool_analog_input1": "DOUBLE",
    "tool_output_voltage": "INT32", "tool_output_current": "DOUBLE", "tool_temperature": "DOUBLE",
    "payload": "DOUBLE", "output_bit_registers0_to_31": "UINT32", "output_bit_registers32_to_63": "UINT32",
    "ft_raw_wrench": "VECTOR6D",
}
OUTPUT_TYPES.update({f"output_int_register_{i}": "INT32" for i in range(48)})
OUTPUT_TYPES.update({f"output_double_register_{i}": "DOUBLE" for i in range(48)})


class RtdeProtocolError(ConnectionError):
    """The peer broke the RTDE protocol, refused a request, or did not answer in time."""


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise RtdeProtocolError("connection closed by the peer")
        buf += chunk
    return bytes(buf)


def send_package(sock: socket.socket, ptype: int, payload: bytes = b"") -> None:
    sock.sendall(HEADER.pack(HEADER.size + len(payload), ptype) + payload)


def recv_package(sock: socket.socket) -> tuple[int, bytes]:
    size, ptype = HEADER.unpack(_recv_exact(sock, HEADER.size))
    if size < HEADER.size:
        raise RtdeProtocolError(f"bad package size {size}")
    return ptype, _recv_exact(sock, size - HEADER.size)


def _recv_reply(sock: socket.socket, ptype: int) -> bytes:
    """The next package of type ``ptype``, skipping text messages and stray data packages."""
    while True:
        t, payload = recv_package(sock)
        if t == ptype:
            return payload
        if t not in (TEXT_MESSAGE, DATA_PACKAGE):
            raise RtdeProtocolError(f"expected package type {ptype}, got {t}")


def pack_values(types: list[str], values: list) -> bytes:
    out = bytearray()
    for tname, v in zip(types, values):
        code = TYPE_CODES[tname]
        out += struct.pack(">" + code, *(v if code[0].isdigit() else (v,)))
    return bytes(out)


def unpack_values(types: list[str], payload: bytes) -> list:
    values, offset = [], 0
    for tname in types:
        s = struct.Struct(">" + TYPE_CODES[tname])
        v = s.unpack_from(payload, offset)
        offset += s.size
        values.append(list(v) if len(v) > 1 else v[0])
    return values


# ---------------------------------------------------------------------------------------------
# client side: the driver's pre-flight probe


@dataclass(frozen=True)
class ProbeResult:
    """What a controller answered during the probe."""

    controller_version: tuple[int, int, int, int]
    sample: dict
    """One data package, by variable name."""

    @property
    def is_e_series(self) -> bool:
        return self.controller_version[0] >= 5


def probe_rtde(host: str, port: int = 30004, timeout: float = 2.0,
               variables: tuple[str, ...] = ("timestamp",), frequency: float = 125.0) -> ProbeResult:
    """Walk the RTDE receive handshake with ``timeout`` on every step; raise RtdeProtocolError
    (or OSError for an unreachable host) naming the step that failed. Blocks at most about
    ``timeout`` per step; closes its socket on every path."""
    step = "connect"
    try:
        with socket.create_connection((host, port), timeout=timeout) as sock:
            sock.settimeout(timeout)
            step = "request protocol version 2"
            send_package(sock, REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2))
            if not struct.unpack(">B", _recv_reply(sock, REQUEST_PROTOCOL_VERSION)[:1])[0]:
                raise RtdeProtocolError("the controller refused RTDE protocol version 2 (controller too old?)")
            step = "get controller version"
            send_package(sock, GET_URCONTROL_VERSION)
            version = struct.unpack(">IIII", _recv_reply(sock, GET_URCONTROL_VERSION)[:16])
            step = "set up outputs"
            send_package(sock, CONTROL_PACKAGE_SETUP_OUTPUTS,
                         struct.pack(">d", frequency) + ",".join(variables).encode())
            reply = _recv_reply(sock, CONTROL_PACKAGE_SETUP_OUTPUTS)
            types = reply[1:].decode(errors="replace").split(",")
            missing = [n for n, t in zip(variables, types) if t in ("NOT_FOUND", "IN_USE")]
            if missing or len(types) != len(variables):
                raise RtdeProtocolError(f"the controller does not serve {missing or types}")
            step = "start"
            send_package(sock, CONTROL_PACKAGE_START)
            if not struct.unpack(">B", _recv_reply(sock, CONTROL_PACKAGE_START)[:1])[0]:
                raise RtdeProtocolError("the controller refused to start data synchronisation")
            step = "first data package"
            payload = _recv_reply(sock, DATA_PACKAGE)
            values = unpack_values(types, payload[1:])
            step = "pause"
            send_package(sock, CONTROL_PACKAGE_PAUSE)
            return ProbeResult(tuple(version), dict(zip(variables, values)))
    except TimeoutError as e:
        raise RtdeProtocolError(f"RTDE at {host}:{port}: no answer within {timeout:g} s at step '{step}'") from e
    except RtdeProtocolError as e:
        raise RtdeProtocolError(f"RTDE at {host}:{port}: step '{step}': {e}") from e


# ---------------------------------------------------------------------------------------------
# server side: a minimal controller for loopback tests


def default_state() -> dict:
    """A powered, running, idle e-Series arm at the UR5e home pose."""
    return {
        "timestamp": 0.0, "actual_q": [0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], "actual_qd": [0.0] * 6,
        "target_q": [0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0],
        "actual_TCP_pose": [0.4, 0.1, 0.3, 0.0, 3.1416, 0.0], "robot_mode": 7, "safety_mode": 1,
        "safety_status_bits": 1, "runtime_state": 2, "robot_status_bits": 3, "speed_scaling": 1.0,
    }


def _zero(tname: str):
    code = TYPE_CODES[tname]
    n = int(code[0]) if code[0].isdigit() else 1
    z: float | bool = False if code == "?" else 0
    return [z] * n if n > 1 else z


class RtdeServer:
    """A minimal RTDE controller: handshake, output setup, start/pause, data packages.

    ``state`` holds the served values by variable name (anything missing is served as zero);
    ``timestamp`` advances by 1/frequency per package unless ``stalled`` is set (what a stalled
    controller looks like to a client). ``drop()`` closes every client connection at once.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 30004, version: tuple[int, int, int, int] = (5, 12, 0, 0)):
        self.version = version
        self.state = default_state()
        self.stalled = False
        self.lock = threading.Lock()
        self._sock = socket.create_server((host, port), reuse_port=False)
        self._sock.settimeout(0.2)
        self.address = self._sock.getsockname()
        self._clients: list[socket.socket] = []
        self._accepted = 0  # RTDE connections accepted so far
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._accept_loop, daemon=True, name="rtde-accept")

    def start(self) -> RtdeServer:
        self._thread.start()
        return self

    def set(self, name: str, value) -> None:
        with self.lock:
            self.state[name] = value

    def drop(self) -> None:
        """Close every client connection (a cable pulled)."""
        with self.lock:
            clients, self._clients = self._clients, []
        for c in clients:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            c.close()

    def close(self) -> None:
        self._closed.set()
        self.drop()
        self._sock.close()
        self._thread.join(timeout=2.0)

    def _accept_loop(self) -> None:
        while not self._closed.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self.lock:
                self._clients.append(conn)
                self._accepted += 1
                conn_id = self._accepted
            threading.Thread(target=self._serve, args=(conn, conn_id), daemon=True, name="rtde-client").start()

    def _serve(self, conn: socket.socket, conn_id: int = 0) -> None:
        recipe: list[tuple[str, str]] = []
        inputs: list[list[tuple[str, str]]] = []  # input recipe i+1 (ids count from 1 per connection)
        frequency = 125.0
        streaming = threading.Event()
        sender: threading.Thread | None = None
        send_lock = threading.Lock()  # the stream thread and this one both send on conn

        def reply(ptype: int, payload: bytes) -> None:
            with send_lock:
                send_package(conn, ptype, payload)
        try:
            while not self._closed.is_set():
                ptype, payload = recv_package(conn)
                if ptype == REQUEST_PROTOCOL_VERSION:
                    (version,) = struct.unpack(">H", payload[:2])
                    reply(REQUEST_PROTOCOL_VERSION, struct.pack(">B", 1 if version in (1, 2) else 0))
                elif ptype == GET_URCONTROL_VERSION:
                    reply(GET_URCONTROL_VERSION, struct.pack(">IIII", *self.version))
                elif ptype == CONTROL_PACKAGE_SETUP_OUTPUTS:
                    (frequency,) = struct.unpack(">d", payload[:8])
                    # ur_rtde ends its list with a comma: drop the empty name
                    names = [n for n in payload[8:].decode().split(",") if n]
                    types = [OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
                    ok = "NOT_FOUND" not in types
                    recipe = list(zip(names, types)) if ok else []
                    reply(CONTROL_PACKAGE_SETUP_OUTPUTS, struct.pack(">B", 1 if ok else 0) + ",".join(types).encode())
                elif ptype == CONTROL_PACKAGE_SETUP_INPUTS:
                    names = [n for n in payload.decode().split(",") if n]
                    taken = self.inputs_in_use(names)
                    types = ["IN_USE" if n in taken else input_type(n) for n in names]
                    recipe_id = 0
                    if not taken:
                        inputs.append(list(zip(names, types)))
                        recipe_id = len(inputs)
                    reply(CONTROL_PACKAGE_SETUP_INPUTS, struct.pack(">B", recipe_id) + ",".join(types).encode())
                elif ptype == CONTROL_PACKAGE_START:
                    reply(CONTROL_PACKAGE_START, struct.pack(">B", 1 if recipe else 0))
                    if recipe and sender is None:
                        streaming.set()
                        sender = threading.Thread(target=self._stream, daemon=True, name="rtde-stream",
                                                  args=(conn, recipe, frequency, streaming, send_lock))
                        sender.start()
                elif ptype == CONTROL_PACKAGE_PAUSE:
                    streaming.clear()
                    if sender is not None:
                        sender.join(timeout=1.0)
                        sender = None
                    reply(CONTROL_PACKAGE_PAUSE, struct.pack(">B", 1))
                elif ptype == DATA_PACKAGE and payload and 1 <= payload[0] <= len(inputs):
                    names_types = inputs[payload[0] - 1]
                    values = unpack_values([t for _, t in names_types], payload[1:])
                    self.on_input(dict(zip([n for n, _ in names_types], values)), conn_id)
                # anything else: ignored
        except (OSError, RtdeProtocolError, struct.error):
            pass
        finally:
            streaming.clear()
            conn.close()

    def inputs_in_use(self, names: list[str]) -> frozenset[str]:
        """The inputs of a requested recipe that another client (a fieldbus adapter) holds; a
        plain server has none."""
        return frozenset()

    def on_input(self, values: dict, conn_id: int) -> None:
        """A data package the client sent on RTDE connection ``conn_id`` (1, 2, … in the order
        accepted). A plain server ignores it."""

    def _stream(self, conn: socket.socket, recipe: list[tuple[str, str]], frequency: float,
                streaming: threading.Event, send_lock: threading.Lock) -> None:
        period = 1.0 / max(frequency, 1.0)
        next_t = time.monotonic()
        try:
            while streaming.is_set() and not self._closed.is_set():
                with self.lock:
                    if not self.stalled:
                        self.state["timestamp"] = float(self.state.get("timestamp", 0.0)) + period
                    values = [self.state.get(n, _zero(t)) for n, t in recipe]
                    stalled = self.stalled
                if not stalled:  # a stalled controller sends nothing: the client's timestamp freezes
                    data = struct.pack(">B", 1) + pack_values([t for _, t in recipe], values)
                    with send_lock:
                        send_package(conn, DATA_PACKAGE, data)
                next_t += period
                time.sleep(max(0.0, next_t - time.monotonic()))
        except OSError:
            pass


def input_type(name: str) -> str:
    """RTDE type of a controller input (RTDE guide, "Controller input")."""
    if name.startswith("input_int_register_") or name == "speed_slider_mask":
        return "INT32" if name.startswith("input_int") else "UINT32"
    if name.startswith("input_double_register_") or name == "speed_slider_fraction":
        return "DOUBLE"
    if name.startswith("input_bit_register"):
        return "BOOL" if name[len("input_bit_register_"):].isdigit() else "UINT32"
    if name == "external_force_torque":
        return "VECTOR6D"
    if name.startswith("standard_digital_output") or name.startswith("configurable_digital_output"):
        return "UINT8"
    return "DOUBLE"


# ---------------------------------------------------------------------------------------------
# the controller side of ur_rtde's control script, for loopback tests of RTDEControlInterface

CMD_NO_CMD, CMD_SERVOJ, CMD_SERVO_STOP, CMD_SET_PAYLOAD, CMD_GET_STEPTIME = 0, 11, 16, 17, 26
CMD_SET_TCP, CMD_IS_JOINTS_WITHIN_SAFETY_LIMITS, CMD_STOP_SCRIPT = 29, 37, 255
CONTINUOUS_COMMANDS = {9, 10, 11, 12, 24, 25, 26, 27, 38, 55, 96, 99}
"""ur_rtde sends these without waiting for the script's "done" (rtde_control_interface.cpp)."""
SCRIPT_RDY_FOR_CMD, SCRIPT_DONE_WITH_CMD = 1, 2
RUNTIME_STOPPED, RUNTIME_PLAYING = 1, 2


class UrControllerServer(RtdeServer):
    """An RtdeServer that also plays what ur_rtde's RTDEControlInterface needs from a controller:
    the dashboard server (29999), the script ports (30001–30003: an uploaded script "runs"), and
    the command handshake of ur_rtde's control script over the RTDE registers — a command in
    ``input_int_register_0`` with its arguments in the double registers, ``output_int_register_0``
    answering 1 (ready) / 2 (done). servoJ setpoints become ``actual_q`` at once.

    ``commands`` records every command ({"cmd", "doubles", "connection": the RTDE connection it
    came on, "t"}); ``dashboard`` every
    dashboard line; :meth:`drop_after` closes the RTDE connections right after the n-th next
    servoJ arrives (a cable glitch in the middle of a stream).
    """

    def __init__(self, host: str = "127.0.0.1", version: tuple[int, int, int, int] = (5, 12, 0, 0),
                 program_start_s: float = 0.2):
        super().__init__(host, 30004, version)
        self.program_start_s = program_start_s
        """An uploaded program runs after this (a controller compiles and starts it; real ones take
        longer), so a reconnect that re-uploads ur_rtde's script takes at least this."""
        self.commands: list[dict] = []
        self.dashboard: list[str] = []
        self.scripts = 0
        self.script_ports: list[int] = []
        self.drop_after_servo: int | None = None
        self._servos = 0
        self.state.update({"robot_status_bits": 1, "runtime_state": RUNTIME_STOPPED, "output_int_register_0": 0,
                           "output_int_register_1": 1, "output_double_register_0": 0.002,
                           "output_int_register_24": 0, "output_int_register_25": 1,
                           "output_double_register_24": 0.002})
        self.remote_control = True
        """False: the pendant is in local mode (the dashboard's 'is in remote control' says false)."""
        self.fieldbus = False
        """True: a fieldbus adapter (EtherNet/IP, PROFINET, MODBUS) holds the input registers 0–23."""
        self.script_starts = True
        """False: an uploaded program never starts (a popup on the pendant); it never starts either
        while the arm is not RUNNING (robot_mode 7)."""
        self._extra = [socket.create_server((host, port)) for port in (29999, 30001, 30002, 30003)]
        for srv in self._extra:
            srv.settimeout(0.2)

    def drop_after(self, n: int) -> None:
        """Close the RTDE connections right after the n-th servoJ from now arrives."""
        with self.lock:
            self.drop_after_servo = self._servos + n

    def start(self) -> UrControllerServer:
        super().start()
        for srv in self._extra:
            handler = self._dashboard_client if srv.getsockname()[1] == 29999 else self._script_client
            threading.Thread(target=self._accept_other, args=(srv, handler), daemon=True).start()
        return self

    def close(self) -> None:
        for srv in self._extra:
            srv.close()
        super().close()

    def inputs_in_use(self, names: list[str]) -> frozenset[str]:
        if not self.fieldbus:
            return frozenset()
        lower = tuple(f"input_{kind}_register_{i}" for kind in ("int", "double", "bit") for i in range(24))
        return frozenset(n for n in names if n in lower)

    def _program(self, running: bool) -> None:
        with self.lock:
            if running and not (self.script_starts and self.state.get("robot_mode") == 7):
                return
            self.state["robot_status_bits"] = 3 if running else 1  # power on | program running
            self.state["runtime_state"] = RUNTIME_PLAYING if running else RUNTIME_STOPPED
            for off in (0, 24):  # the lower and the upper register range (ur_rtde's flag)
                self.state[f"output_int_register_{off}"] = SCRIPT_RDY_FOR_CMD if running else 0

    def _accept_other(self, srv: socket.socket, handler) -> None:
        while not self._closed.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            threading.Thread(target=handler, args=(conn,), daemon=True).start()

    def _script_client(self, conn: socket.socket) -> None:
        port = conn.getsockname()[1]
        conn.settimeout(0.5)
        buf = b""
        try:
            while not self._closed.is_set():
                try:
                    chunk = conn.recv(65536)
                except TimeoutError:
                    chunk = None
                if chunk == b"":
                    break
                if chunk:
                    buf += chunk
                if b"end" in buf and b"def " in buf:  # a whole program arrived: it runs
                    buf = b""
                    with self.lock:
                        self.scripts += 1
                        self.script_ports.append(port)
                    threading.Timer(self.program_start_s, self._program, args=(True,)).start()
        except OSError:
            pass
        finally:
            conn.close()

    def _dashboard_client(self, conn: socket.socket) -> None:
        answers = {"polyscopeversion": "URSoftware 5.12.0.1101319 (Jan 01 2022)",
                   "get serial number": "20215500001", "is in remote control": "true",
                   "robotmode": "Robotmode: RUNNING", "safetystatus": "Safetystatus: NORMAL",
                   "programstate": "PLAYING rtde_control", "get robot model": "UR5"}
        try:
            conn.sendall(b"Connected: Universal Robots Dashboard Server\n")
            f = conn.makefile("rb")
            for raw in f:
                line = raw.decode(errors="replace").strip()
                with self.lock:
                    self.dashboard.append(line)
                key = line.lower()
                if key == "is in remote control":
                    answer = "true" if self.remote_control else "false"
                elif key == "stop":
                    self._program(False)
                    answer = "Stopped"
                elif key == "unlock protective stop":
                    answer = "Protective stop releasing"
                elif key == "quit":
                    conn.sendall(b"Disconnected\n")
                    break
                else:
                    answer = answers.get(key, f"could not understand: '{line}'")
                conn.sendall(answer.encode() + b"\n")
        except OSError:
            pass
        finally:
            conn.close()

    def on_input(self, values: dict, conn_id: int) -> None:
        off = 24 if "input_int_register_24" in values else 0  # ur_rtde's upper range registers
        cmd = values.get(f"input_int_register_{off}")
        if cmd is None:
            return
        drop = False
        with self.lock:
            running = self.state["runtime_state"] == RUNTIME_PLAYING
            if cmd == CMD_NO_CMD:
                if running:
                    self.state[f"output_int_register_{off}"] = SCRIPT_RDY_FOR_CMD
                return
            doubles = [values[k] for k in (f"input_double_register_{i}" for i in range(off, 48)) if k in values]
            self.commands.append({"cmd": int(cmd), "doubles": doubles, "connection": conn_id, "t": time.monotonic(),
                                  "register": off})
            if cmd == CMD_SERVOJ:
                self.state["actual_q"] = doubles[:6]
                self.state["target_q"] = doubles[:6]
                self._servos += 1
                drop = self.drop_after_servo is not None and self._servos >= self.drop_after_servo
            elif cmd == CMD_STOP_SCRIPT:
                self.state["robot_status_bits"] = 1
                self.state["runtime_state"] = RUNTIME_STOPPED
                return
            if cmd not in CONTINUOUS_COMMANDS:
                self.state[f"output_int_register_{off}"] = SCRIPT_DONE_WITH_CMD
        if drop:
            self.drop_after_servo = None
            threading.Thread(target=self.drop, daemon=True).start()


def main(argv: list[str] | None = None) -> int:
    """Run an RtdeServer (``--control``: a UrControllerServer); print ``listening HOST PORT`` and
    obey stdin lines: ``set NAME v1,v2,...`` (or one number), ``stall``, ``resume``, ``drop``,
    ``drop_after_servo N``, ``remote_control on|off``, ``fieldbus on|off``, ``script_starts on|off``,
    ``dump`` (prints a JSON line), ``quit``. Answers ``ok CMD``."""
    p = argparse.ArgumentParser(prog="python -m fitngp.drivers.rtde_wire", description=main.__doc__)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=30004)
    p.add_argument("--control", action="store_true",
                   help="also play ur_rtde's control side (dashboard, script ports, command handshake)")
    args = p.parse_args(argv)
    server = (UrControllerServer(args.host) if args.control else RtdeServer(args.host, args.port)).start()
    print("listening", *server.address[:2], flush=True)
    try:
        for line in sys.stdin:
            cmd, *rest = line.split()
            if cmd == "set":
                name, raw = rest[0], rest[1]
                vals = [float(x) for x in raw.split(",")]
                server.set(name, vals if len(vals) > 1 else (int(vals[0]) if vals[0].is_integer()
                                                                 and OUTPUT_TYPES.get(name, "DOUBLE") != "DOUBLE"
                                                                 else vals[0]))
            elif cmd == "stall":
                server.stalled = True
            elif cmd == "resume":
                server.stalled = False
            elif cmd == "drop":
                server.drop()
            elif cmd == "drop_after_servo" and isinstance(server, UrControllerServer):
                server.drop_after(int(rest[0]))
            elif cmd in ("remote_control", "fieldbus", "script_starts") and isinstance(server, UrControllerServer):
                setattr(server, cmd, rest[0] == "on")
            elif cmd == "dump":  # one JSON line: the state and what the server received
                with server.lock:
                    print(json.dumps({"state": server.state, "commands": getattr(server, "commands", []),
                                      "dashboard": getattr(server, "dashboard", []),
                                      "scripts": getattr(server, "scripts", 0),
                                      "script_ports": getattr(server, "script_ports", [])}), flush=True)
            elif cmd == "quit":
                break
            print("ok", cmd, flush=True)
    finally:
        server.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
