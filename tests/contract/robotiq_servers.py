"""Robotiq grippers behind implementations that are not ours, for the driver's contract suite.

* :class:`PymodbusGripper`: pymodbus's own Modbus RTU server (its framer, CRC and request
  decoding, on a tty it opens with pyserial) serving the registers of a :class:`GripperModel`.
* :class:`PtyPair`: two ptys joined master to master (a null-modem cable): the driver opens one
  end, pymodbus the other.
* :class:`TcpBridge`: a TCP port forwarding raw bytes to a pty, as an e-Series controller
  forwards its tool communication interface (the wrist's RS-485) to a TCP port: the driver
  opens it as ``socket://127.0.0.1:PORT`` through pyserial's ``serial_for_url``.
* :class:`UrcapServer`: a TCP server speaking the Robotiq URCap's text protocol
  (``SET POS 100 GTO 1`` → ``ack``, ``GET STA`` → ``STA 3``) over a :class:`GripperModel`.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import select
import socket
import threading
import tty

from pymodbus import FramerType
from pymodbus.constants import ExcCodes
from pymodbus.datastore import ModbusDeviceContext, ModbusServerContext
from pymodbus.server import ModbusSerialServer

from contract.robotiq_model import GripperModel

ACTION_REGISTER, STATUS_REGISTER = 0x03E8, 0x07D0


def _pty() -> tuple[int, int, str]:
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    return master, slave, os.ttyname(slave)


def _pump(pairs: list[tuple[int | socket.socket, int | socket.socket]], stop: threading.Event) -> None:
    """Copy bytes both ways between file descriptors or sockets until ``stop`` or an end closes."""
    def fd(x):
        return x.fileno() if isinstance(x, socket.socket) else x

    def read(x) -> bytes:
        return x.recv(4096) if isinstance(x, socket.socket) else os.read(x, 4096)

    def write(x, data: bytes) -> None:
        if isinstance(x, socket.socket):
            x.sendall(data)
        else:
            os.write(x, data)
    ends = {fd(a): (a, b) for a, b in pairs} | {fd(b): (b, a) for a, b in pairs}
    while not stop.is_set():
        try:
            ready, _, _ = select.select(list(ends), [], [], 0.05)
            for f in ready:
                src, dst = ends[f]
                data = read(src)
                if not data:
                    return
                write(dst, data)
        except (OSError, ValueError):
            return


class PtyPair:
    """Two ptys joined master to master; ``a`` and ``b`` are the slave paths of the two ends."""

    def __init__(self):
        self._ma, self._sa, self.a = _pty()
        self._mb, self._sb, self.b = _pty()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=_pump, args=([(self._ma, self._mb)], self._stop), daemon=True)
        self._thread.start()
        self._unplugged = False

    def unplug(self) -> None:
        """Pull the cable at the driver's end: its pty's master closes, as a USB adapter that is gone."""
        self._unplugged = True
        self._stop.set()
        self._thread.join(timeout=1.0)
        os.close(self._ma)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        for f in (self._sa, self._mb, self._sb) if self._unplugged else (self._ma, self._sa, self._mb, self._sb):
            os.close(f)


class _GripperRegisters(ModbusDeviceContext):
    """The gripper's two register blocks on top of pymodbus's device context: FC16 at 0x03E8
    writes the action request, FC03/FC04 at 0x07D0 read the status; anything else is refused
    with ILLEGAL_ADDRESS, as the gripper does."""

    def __init__(self, model: GripperModel):
        super().__init__()
        self.model = model

    def getValues(self, func_code, address, count=1):  # noqa: N802 - pymodbus's name
        self.model.heard()
        if func_code in (3, 4) and address == STATUS_REGISTER and 1 <= count <= 3:
            b = self.model.status_bytes()
            return [(b[2 * i] << 8) | b[2 * i + 1] for i in range(count)]
        if func_code == 16 and address == ACTION_REGISTER:
            return []
        return ExcCodes.ILLEGAL_ADDRESS

    def setValues(self, func_code, address, values):  # noqa: N802 - pymodbus's name
        self.model.heard()
        if func_code == 16 and address == ACTION_REGISTER and len(values) == 3:
            self.model.write_action(b"".join(int(v).to_bytes(2, "big") for v in values))
            return None
        return ExcCodes.ILLEGAL_ADDRESS


class PymodbusGripper:
    """pymodbus's RTU server on ``port`` (a tty path), slave ``slave_id``, playing ``model``;
    its asyncio loop runs in a thread of its own."""

    def __init__(self, port: str, model: GripperModel, slave_id: int = 9, baudrate: int = 115200):
        self.model = model
        self._loop = asyncio.new_event_loop()
        self._server: ModbusSerialServer | None = None
        started = threading.Event()
        context = ModbusServerContext(devices={slave_id: _GripperRegisters(model)}, single=False)

        async def serve() -> None:
            self._server = ModbusSerialServer(context, framer=FramerType.RTU, port=port, baudrate=baudrate)
            await self._server.serve_forever(background=True)
            started.set()
            await self._server.serving

        def run() -> None:
            asyncio.set_event_loop(self._loop)
            try:
                self._loop.run_until_complete(serve())
            finally:
                self._loop.close()

        self._thread = threading.Thread(target=run, daemon=True, name="pymodbus-gripper")
        self._thread.start()
        if not started.wait(5.0):
            raise RuntimeError(f"pymodbus's serial server did not start on {port}")

    def close(self) -> None:
        if self._server is not None and self._loop.is_running():
            asyncio.run_coroutine_threadsafe(self._server.shutdown(), self._loop).result(timeout=5.0)
        self._thread.join(timeout=5.0)


class TcpBridge:
    """A TCP port on 127.0.0.1 whose one client is joined byte for byte to the master of a pty
    (the gripper end opens the pty's slave path ``device``): the controller's forwarder of its
    tool communication interface. ``url`` is what the driver opens."""

    def __init__(self):
        self._master, self._slave, self.device = _pty()
        self._srv = socket.create_server(("127.0.0.1", 0))
        self._srv.settimeout(0.2)
        self.url = f"socket://127.0.0.1:{self._srv.getsockname()[1]}"
        self._stop = threading.Event()
        self._clients: list[socket.socket] = []
        self._thread = threading.Thread(target=self._accept, daemon=True, name="tcp-bridge")
        self._thread.start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self._clients.append(conn)
            _pump([(conn, self._master)], self._stop)
            conn.close()

    def drop(self) -> None:
        """Close the client's connection (the controller rebooted, the cable pulled)."""
        for c in self._clients:
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)

    def close(self) -> None:
        self._stop.set()
        self.drop()
        self._srv.close()
        self._thread.join(timeout=1.0)
        os.close(self._master)
        os.close(self._slave)


URCAP_SET = {"ACT": None, "GTO": None, "POS": 3, "SPE": 4, "FOR": 5}


class UrcapServer:
    """The Robotiq URCap's socket (port 63352 on a controller) on 127.0.0.1, over ``model``.
    ``lines`` records every command line received."""

    def __init__(self, model: GripperModel):
        self.model = model
        self.lines: list[str] = []
        self._srv = socket.create_server(("127.0.0.1", 0))
        self._srv.settimeout(0.2)
        self.port = self._srv.getsockname()[1]
        self._stop = threading.Event()
        self._conns: list[socket.socket] = []
        self._thread = threading.Thread(target=self._accept, daemon=True, name="urcap-server")
        self._thread.start()
        # the URCap polls the gripper itself on the controller: the gripper's 1 s communication
        # watchdog never trips behind it, whatever our client does
        threading.Thread(target=self._poll, daemon=True, name="urcap-poll").start()

    def _poll(self) -> None:
        while not self._stop.wait(0.1):
            self.model.heard()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self._conns.append(conn)
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def answer(self, line: str) -> str:
        words = line.split()
        if len(words) >= 3 and words[0] == "SET" and len(words) % 2 == 1:
            action = bytearray(self.model.action)
            for name, value in zip(words[1::2], words[2::2]):
                if name not in URCAP_SET or not value.isdigit():
                    return "?"
                v = int(value)
                if name == "ACT":
                    action[0] = (action[0] & ~0x01) | (0x01 if v else 0)
                elif name == "GTO":
                    action[0] = (action[0] & ~0x08) | (0x08 if v else 0)
                else:
                    action[URCAP_SET[name]] = min(max(v, 0), 255)
            self.model.write_action(bytes(action))
            return "ack"
        if len(words) == 2 and words[0] == "GET":
            s = self.model.status_bytes()
            values = {"ACT": s[0] & 0x01, "GTO": (s[0] >> 3) & 1, "STA": (s[0] >> 4) & 3, "OBJ": (s[0] >> 6) & 3,
                      "FLT": s[2], "PRE": s[3], "POS": s[4], "SPE": self.model.action[4],
                      "FOR": self.model.action[5]}
            if words[1] in values:
                return f"{words[1]} {values[words[1]]}"
        return "?"

    def _serve(self, conn: socket.socket) -> None:
        f = conn.makefile("rb")
        try:
            for raw in f:
                line = raw.decode(errors="replace").strip()
                self.lines.append(line)
                conn.sendall(self.answer(line).encode() + b"\n")
        except OSError:
            pass
        finally:
            conn.close()

    def drop(self) -> None:
        for c in self._conns:
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)

    def close(self) -> None:
        self._stop.set()
        self.drop()
        self._srv.close()
        self._thread.join(timeout=1.0)
