"""The physical Robotiq 2F-85 behind its register map, without any transport: what every test
gripper shares (our pty emulator, the pymodbus RTU server, the URCap socket server).

What it models beyond an ideal register file, each because a real gripper does it:

* travel limits: a 2F-85 without an object stops at about gPO 13 (open) and 228 (closed), not at
  0 / 255; a request beyond them ends there with gOBJ = 3 (at the requested position, no object);
* activation is a motion: the fingers close and open once (gSTA 1) before gSTA = 3, and an action
  requested meanwhile is fault 0x05 (0x07 when rACT is not set at all);
* a motion starts on a rising edge of rGTO or a changed rPR/rSP/rFR while rGTO is set: writing
  the same request again does NOT start a motion, and gOBJ (valid only while gGTO = 1) keeps
  describing the previous one;
* the communication watchdog: an activated gripper that receives nothing for ``comm_watchdog_s``
  (1 s on the real one) raises minor fault 0x09; a reset (rACT = 0) clears every fault;
* ``fault`` may be set by a test (e.g. 0x08 over-temperature, 0x0E overcurrent).

Registers are the 6 bytes of each block, as the manual lists them: action
``[rACT|rGTO…, 0, 0, rPR, rSP, rFR]`` and status ``[gACT|gGTO|gSTA|gOBJ, 0, gFLT, gPR, gPO, gCU]``.
"""

from __future__ import annotations

import threading
import time


class GripperModel:
    def __init__(self, travel_s: float = 0.1, activation_s: float = 0.05, open_limit: int = 13,
                 closed_limit: int = 228, comm_watchdog_s: float = 1.0):
        self.travel_s = travel_s  # full stroke at full speed
        self.activation_s = activation_s  # the close-and-open calibration stroke
        self.open_limit = open_limit
        self.closed_limit = closed_limit
        self.comm_watchdog_s = comm_watchdog_s
        self.action = bytearray(6)
        self.position = float(open_limit)  # gPO
        self.obj = 0
        self.sta = 0
        self.fault = 0
        self.object_at: float | None = None  # an object stops the fingers here when closing
        self.motions = 0  # motions started (rGTO edges or new requests)
        self._contact = False
        self._motion_key: tuple[int, int, int] | None = None
        self._activated_at: float | None = None
        self._last = time.monotonic()
        self._last_heard = time.monotonic()
        self.lock = threading.Lock()

    # --- what a transport calls ---------------------------------------------------------------

    def heard(self) -> None:
        """A valid request arrived (feeds the communication watchdog)."""
        with self.lock:
            self._update()
            self._last_heard = time.monotonic()

    def write_action(self, data: bytes) -> None:
        with self.lock:
            self._update()
            old_go = bool(self.action[0] & 0x08)
            self.action[:] = bytes(data[:6])
            act = self.action[0]
            if not act & 0x01:
                self.fault = 0  # a reset clears every fault
                return
            go = bool(act & 0x08)
            key = (self.action[3], self.action[4], self.action[5])
            if go and self.sta != 3:
                self.fault = 0x05  # action delayed: the activation must complete first
            elif go and (not old_go or key != self._motion_key):
                self._motion_key = key
                self._contact = False
                self.obj = 0
                self.motions += 1
            if not go:
                self._motion_key = None

    def status_bytes(self) -> bytes:
        with self.lock:
            self._update()
            act = self.action[0]
            gsta = (act & 0x01) | (act & 0x08) | (self.sta << 4) | ((self.obj if act & 0x08 else 0) << 6)
            return bytes([gsta, 0, self.fault & 0x0F, self.action[3], int(round(self.position)), 0x05])

    # --- the physics --------------------------------------------------------------------------

    def _update(self) -> None:
        now = time.monotonic()
        dt, self._last = now - self._last, now
        act, pr, sp = self.action[0], self.action[3], self.action[4]
        if act & 0x08 and not act & 0x01:
            self.fault = 0x07  # the activation bit must be set before any action
        if not act & 0x01:
            self.sta, self._activated_at, self.obj, self._motion_key = 0, None, 0, None
            return
        if self.sta == 3 and now - self._last_heard > self.comm_watchdog_s and not self.fault:
            self.fault = 0x09  # no communication for at least 1 s
        if self._activated_at is None:
            self._activated_at = now
            self.sta = 1
        if self.sta == 1:
            # the calibration stroke: close, then open again
            f = (now - self._activated_at) / self.activation_s
            span = self.closed_limit - self.open_limit
            if f >= 1.0:
                self.sta, self.position = 3, float(self.open_limit)
            else:
                self.position = self.open_limit + span * (2 * f if f < 0.5 else 2 * (1 - f))
            return
        if not act & 0x08 or self._motion_key is None or self.fault:
            return
        rate = 255.0 / self.travel_s * (0.2 + 0.8 * sp / 255.0)
        target = float(min(max(pr, self.open_limit), self.closed_limit))
        if self._contact:
            return  # holding the object
        if self.object_at is not None and target > self.position >= 0 and self.position <= self.object_at < target:
            target, contact = float(self.object_at), True
        else:
            contact = False
        step = rate * dt
        if abs(target - self.position) <= step:
            self.position = target
            self._contact = contact
            self.obj = 2 if contact else 3
        else:
            self.position += step if target > self.position else -step
            self.obj = 0
