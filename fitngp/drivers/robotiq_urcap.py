"""Robotiq 2F-85 / 2F-140 through the Robotiq Grippers URCap's socket on a UR controller.

On an e-Series arm the gripper usually hangs on the wrist connector, and the Robotiq URCap (a
plug-in on the pendant) owns its RS-485 line. The URCap serves the gripper's registers as text
over TCP (port 63352 on the controller), one command per line:

* ``SET VAR value [VAR value …]`` → ``ack``; variables ``ACT`` (rACT), ``GTO`` (rGTO), ``POS``
  (rPR), ``SPE`` (rSP), ``FOR`` (rFR), set in the order given;
* ``GET VAR`` → ``VAR value``; besides the above, ``STA`` (gSTA), ``OBJ`` (gOBJ), ``FLT`` (gFLT),
  ``PRE`` (gPR, the echo of the requested position); ``POS`` reads gPO, the position.

Activation, moves, faults and the keep-alive are :class:`~fitngp.drivers.robotiq.RobotiqBase`'s,
the same as over Modbus; only the transport differs. Plain sockets, no vendor package.
"""

from __future__ import annotations

import socket
import time

from fitngp.drivers.base import GripperFault
from fitngp.drivers.config import GripperConfig
from fitngp.drivers.robotiq import (
    GripperDisconnected,
    GripperStatus,
    GripperTimeout,
    RobotiqBase,
    rACT,
    rGTO,
)

URCAP_STATUS_VARIABLES = ("ACT", "GTO", "STA", "OBJ", "FLT", "PRE", "POS")


class RobotiqUrcapGripper(RobotiqBase):
    """A Robotiq 2F gripper behind the Robotiq URCap's socket. Implements ``Gripper``."""


    def __init__(self, cfg: GripperConfig):
        super().__init__(cfg)
        self._sock: socket.socket | None = None
        self._buf = b""

    @property
    def is_connected(self) -> bool:
        return self._sock is not None

    @property
    def _where(self) -> str:
        return f"{self.cfg.urcap_host}:{self.cfg.urcap_port}"

    def _open(self) -> None:
        cfg = self.cfg
        try:
            self._sock = socket.create_connection((cfg.urcap_host, cfg.urcap_port), timeout=cfg.timeout_s)
        except OSError as e:
            raise GripperDisconnected(
                f"cannot reach the Robotiq URCap at {self._where}: {e}",
                hint="check the controller's address and that the Robotiq Grippers URCap is installed and the "
                     "gripper shows in its toolbar on the pendant (it serves port 63352)") from e
        self._sock.settimeout(cfg.timeout_s)
        self._buf = b""

    def _close_transport(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def _command(self, line: str) -> str:
        """Send one command line, return the reply line (stripped)."""
        with self._lock:
            sock = self._sock
            if sock is None:
                raise GripperDisconnected("the gripper is not connected", hint="connect first")
            try:
                sock.sendall(line.encode() + b"\n")
                while b"\n" not in self._buf:
                    chunk = sock.recv(256)
                    if not chunk:
                        raise ConnectionResetError("the URCap closed the connection")
                    self._buf += chunk
            except TimeoutError as e:
                self._buf = b""
                raise GripperTimeout(f"the Robotiq URCap at {self._where} did not answer {line!r} within "
                                     f"{self.cfg.timeout_s:g} s",
                                     hint="check the gripper in the URCap's toolbar on the pendant") from e
            except OSError as e:
                self._sock = None
                self._closing.set()
                sock.close()
                raise GripperDisconnected(f"the connection to the Robotiq URCap at {self._where} is lost: {e}",
                                          hint="check the network and the controller, then reconnect") from e
            finally:
                self._last_exchange = time.monotonic()
            reply, _, self._buf = self._buf.partition(b"\n")
        return reply.decode(errors="replace").strip()

    def _set(self, *pairs: tuple[str, int]) -> None:
        line = "SET " + " ".join(f"{k} {int(v)}" for k, v in pairs)
        reply = self._command(line)
        if reply != "ack":
            raise GripperFault(f"the Robotiq URCap answered {reply!r} to {line!r}",
                               hint="check the URCap version and that the gripper is connected to it")

    def _get(self, var: str) -> int:
        reply = self._command(f"GET {var}")
        name, _, value = reply.partition(" ")
        if name != var or not value.strip().lstrip("-").isdigit():
            raise GripperFault(f"the Robotiq URCap answered {reply!r} to 'GET {var}'",
                               hint="check the URCap version and that the gripper is connected to it")
        return int(value)

    def _write(self, action: int, position: int = 0, speed: int = 0, force: int = 0) -> None:
        if not action & rACT:
            self._set(("ACT", 0), ("GTO", 0))
            return
        self._set(("POS", position), ("SPE", speed), ("FOR", force), ("ACT", 1), ("GTO", int(bool(action & rGTO))))

    def status(self) -> GripperStatus:
        """Read the status variables one by one; never raises for a fault code."""
        v = {name: self._get(name) for name in URCAP_STATUS_VARIABLES}
        st = GripperStatus(activated=bool(v["ACT"]), going=bool(v["GTO"]), sta=v["STA"], obj=v["OBJ"],
                           fault=v["FLT"] & 0x0F, position_request=v["PRE"], position=v["POS"], current_ma=0.0)
        return st
