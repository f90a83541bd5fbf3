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

Every package is ``uint16 size (header included), uint8 type, payload``, big-endian.
"""

from __future__ import annotations

import argparse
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
            return ProbeResult(tuple(version), dict(zip(variables, values)))  # type: ignore[arg-type]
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
        "safety_status_bits": 1, "runtime_state": 1, "robot_status_bits": 3, "speed_scaling": 1.0,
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
            threading.Thread(target=self._serve, args=(conn,), daemon=True, name="rtde-client").start()

    def _serve(self, conn: socket.socket) -> None:
        recipe: list[tuple[str, str]] = []
        frequency = 125.0
        streaming = threading.Event()
        sender: threading.Thread | None = None
        try:
            while not self._closed.is_set():
                ptype, payload = recv_package(conn)
                if ptype == REQUEST_PROTOCOL_VERSION:
                    (version,) = struct.unpack(">H", payload[:2])
                    send_package(conn, REQUEST_PROTOCOL_VERSION, struct.pack(">B", 1 if version in (1, 2) else 0))
                elif ptype == GET_URCONTROL_VERSION:
                    send_package(conn, GET_URCONTROL_VERSION, struct.pack(">IIII", *self.version))
                elif ptype == CONTROL_PACKAGE_SETUP_OUTPUTS:
                    (frequency,) = struct.unpack(">d", payload[:8])
                    # ur_rtde ends its list with a comma: drop the empty name
                    names = [n for n in payload[8:].decode().split(",") if n]
                    types = [OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
                    ok = "NOT_FOUND" not in types
                    recipe = list(zip(names, types)) if ok else []
                    send_package(conn, CONTROL_PACKAGE_SETUP_OUTPUTS,
                                 struct.pack(">B", 1 if ok else 0) + ",".join(types).encode())
                elif ptype == CONTROL_PACKAGE_SETUP_INPUTS:
                    names = [n for n in payload.decode().split(",") if n]
                    types = ["INT32" if "int" in n else "DOUBLE" if "double" in n else "UINT32" for n in names]
                    send_package(conn, CONTROL_PACKAGE_SETUP_INPUTS, struct.pack(">B", 2) + ",".join(types).encode())
                elif ptype == CONTROL_PACKAGE_START:
                    send_package(conn, CONTROL_PACKAGE_START, struct.pack(">B", 1 if recipe else 0))
                    if recipe and sender is None:
                        streaming.set()
                        sender = threading.Thread(target=self._stream, args=(conn, recipe, frequency, streaming),
                                                  daemon=True, name="rtde-stream")
                        sender.start()
                elif ptype == CONTROL_PACKAGE_PAUSE:
                    streaming.clear()
                    if sender is not None:
                        sender.join(timeout=1.0)
                        sender = None
                    send_package(conn, CONTROL_PACKAGE_PAUSE, struct.pack(">B", 1))
                # DATA_PACKAGE from the client (inputs) and anything else: ignored
        except (OSError, RtdeProtocolError, struct.error):
            pass
        finally:
            streaming.clear()
            conn.close()

    def _stream(self, conn: socket.socket, recipe: list[tuple[str, str]], frequency: float,
                streaming: threading.Event) -> None:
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
                    send_package(conn, DATA_PACKAGE, struct.pack(">B", 1) + pack_values([t for _, t in recipe], values))
                next_t += period
                time.sleep(max(0.0, next_t - time.monotonic()))
        except OSError:
            pass


def main(argv: list[str] | None = None) -> int:
    """Run an RtdeServer; print ``listening HOST PORT`` and obey stdin lines:
    ``set NAME v1,v2,...`` (or one number), ``stall``, ``resume``, ``drop``, ``quit``."""
    p = argparse.ArgumentParser(prog="python -m fitngp.drivers.rtde_wire", description=main.__doc__)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=30004)
    args = p.parse_args(argv)
    server = RtdeServer(args.host, args.port).start()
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
            elif cmd == "quit":
                break
            print("ok", cmd, flush=True)
    finally:
        server.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
