"""A Robotiq 2F gripper played on the master side of a pty pair (os.openpty, tty.setraw on the
master, the driver opens os.ttyname(slave)).

It parses Modbus RTU frames with our own framing (FC04 read input registers, FC16 write multiple
registers, also FC03 as the real gripper accepts it), checks their CRC (a bad request gets no
answer, as on a real slave), and plays the gripper of :class:`GripperModel` (travel limits,
activation stroke, the 1 s communication watchdog, faults). The independent check of the same
driver is tests/contract/robotiq_servers.py (pymodbus's RTU server). ``mode`` injects
faults: "silent" (answers nothing), "bad_crc" (corrupts the reply's CRC), "exception"
(Modbus exception 2); ``fault`` sets gFLT; ``unplug()`` closes the master (a pulled cable).
"""

from __future__ import annotations

import os
import select
import struct
import threading
import time
import tty

from contract.robotiq_model import GripperModel
from fitngp.drivers.robotiq import crc16_modbus, with_crc


class RobotiqEmulator(GripperModel):
    def __init__(self, slave_id: int = 9, travel_s: float = 0.1, activation_s: float = 0.05, **model):
        super().__init__(travel_s=travel_s, activation_s=activation_s, **model)
        self.master, self._slave_fd = os.openpty()
        tty.setraw(self.master)
        tty.setraw(self._slave_fd)
        self.port = os.ttyname(self._slave_fd)
        self.slave_id = slave_id
        self.mode = "normal"
        self.requests: list[bytes] = []
        self._stop = threading.Event()
        self._unplugged = False
        self._thread = threading.Thread(target=self._run, daemon=True, name="robotiq-emulator")
        self._thread.start()

    # --- the serial line -----------------------------------------------------------------------

    def _reply(self, frame: bytes) -> bytes | None:
        slave, fc = frame[0], frame[1]
        if slave != self.slave_id:
            return None
        if self.mode == "exception":
            return with_crc(bytes([slave, fc | 0x80, 0x02]))
        if fc in (0x03, 0x04):
            addr, count = struct.unpack(">HH", frame[2:6])
            if addr != 0x07D0 or count > 3:
                return with_crc(bytes([slave, fc | 0x80, 0x02]))
            data = self.status_bytes()[:2 * count]
            return with_crc(bytes([slave, fc, len(data)]) + data)
        if fc == 0x10:
            addr, count, nbytes = struct.unpack(">HHB", frame[2:7])
            if addr != 0x03E8 or count != 3 or nbytes != 6:
                return with_crc(bytes([slave, fc | 0x80, 0x02]))
            self.write_action(frame[7:13])
            return with_crc(frame[:6])
        return with_crc(bytes([slave, fc | 0x80, 0x01]))

    @staticmethod
    def _frame_len(buf: bytes) -> int | None:
        if len(buf) < 2:
            return None
        if buf[1] in (0x03, 0x04):
            return 8
        if buf[1] == 0x10:
            return 9 + buf[6] if len(buf) >= 7 else None
        return len(buf)  # unknown function: take what came

    def _run(self) -> None:
        buf = b""
        last_byte = time.monotonic()
        while not self._stop.is_set():
            try:
                r, _, _ = select.select([self.master], [], [], 0.02)
            except (OSError, ValueError):
                return
            if not r:
                if buf and time.monotonic() - last_byte > 0.02:  # inter-frame silence: drop a partial frame
                    buf = b""
                continue
            try:
                chunk = os.read(self.master, 256)
            except OSError:
                return
            last_byte = time.monotonic()
            buf += chunk
            n = self._frame_len(buf)
            if n is None or len(buf) < n:
                continue
            frame, buf = buf[:n], buf[n:]
            self.requests.append(frame)
            if crc16_modbus(frame) != 0 or self.mode == "silent":
                continue  # a Modbus slave does not answer a frame it cannot trust
            if frame[0] == self.slave_id:
                self.heard()
            reply = self._reply(frame)
            if reply is None:
                continue
            if self.mode == "bad_crc":
                reply = reply[:-1] + bytes([reply[-1] ^ 0xFF])
            try:
                os.write(self.master, reply)
            except OSError:
                return

    def unplug(self) -> None:
        """Close the master side: the adapter is gone."""
        self._unplugged = True
        self._stop.set()
        self._thread.join(timeout=1.0)
        os.close(self.master)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        if not self._unplugged:
            os.close(self.master)
        os.close(self._slave_fd)
