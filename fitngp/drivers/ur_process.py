"""The UR driver in a child process: ur_rtde never runs in the app's process.

Why: ur_rtde's constructors hold the GIL and never time out (a connect that waits for the
control script to start freezes every thread of the app, the operator UI too, for up to
5 s), and ur_rtde 1.6.5 has been seen to crash its process with SIGSEGV when the RTDE
connection drops in the middle of a stream (its receive thread and the in-call reconnect of
``sendCommand`` reconnect at the same time; tests/test_driver_ur_loopback.py). In a child
process neither can freeze or kill the app: a hung call is bounded by a timeout here, and a
crash is an :class:`ArmDisconnected` that says so.

:class:`UrArmProcess` implements ``Arm`` by forwarding to a :class:`~fitngp.drivers.ur.UrArm`
in a ``spawn``-ed child over three pipes: one for the blocking calls (connect, execute, close,
recover), one for the reads a UI polls while a move runs (status, joint state, TCP pose,
is_connected), and one that only carries stop requests, so ``stop()`` never waits behind a
running move. Faults come back as the same classes with the same messages.
"""

from __future__ import annotations

import importlib
import logging
import multiprocessing as mp
import sys
import threading
import time
from typing import Any

import numpy as np

from fitngp.drivers import base
from fitngp.drivers.base import ArmDisconnected, ArmFault, ArmStatus, DriverFault, JointState, JointTrajectory
from fitngp.drivers.config import ArmConfig

log = logging.getLogger(__name__)

START_TIMEOUT_S = 30.0  # the child imports numpy/scipy and fitngp before it answers
QUERY_TIMEOUT_S = 0.5


def _load(path: str | None) -> Any:
    """'module:attribute' → the attribute (None stays None)."""
    if not path:
        return None
    module, _, attr = path.partition(":")
    return getattr(importlib.import_module(module), attr)


def _fault_tuple(e: BaseException) -> tuple:
    if isinstance(e, DriverFault):
        return ("fault", type(e).__name__, str(e), e.hint)
    return ("error", type(e).__name__, repr(e), "")


def _raise(reply: tuple) -> None:
    kind, name, message, hint = reply
    cls = getattr(base, name, None) if kind == "fault" else None
    if not (isinstance(cls, type) and issubclass(cls, DriverFault)):
        raise ArmFault(f"the UR driver process failed: {name}: {message}")
    err = cls.__new__(cls)
    Exception.__init__(err, message)  # str(err) is exactly the child's message
    err.hint = hint
    raise err


def _child_main(cfg: ArmConfig, sdk_path: str | None, probe_path: str | None, use_probe: bool,
                extra_sys_path: list[str], cmd: Any, query: Any, stop: Any) -> None:  # pragma: no cover - child
    sys.path[:0] = [p for p in extra_sys_path if p not in sys.path]
    from fitngp.drivers.ur import UrArm, probe_controller

    sdk_factory = _load(sdk_path)
    probe = _load(probe_path) if probe_path else (probe_controller if use_probe else None)
    arm = UrArm(cfg, sdk=sdk_factory() if sdk_factory else None, probe=probe)

    def stop_loop() -> None:
        while True:
            try:
                stop.recv()
            except (EOFError, OSError):
                arm.stop()  # the app is gone: stop
                return
            arm.stop()
            try:
                stop.send("done")  # the parent waits for this, so a stop never lands on a later move
            except (EOFError, OSError):
                return

    def query_loop() -> None:
        while True:
            try:
                name = query.recv()
            except (EOFError, OSError):
                return
            try:
                if name == "status":
                    value: Any = (arm.status(), arm.status_reason)
                elif name == "is_connected":
                    value = arm.is_connected
                elif name == "joint_state":
                    s = arm.joint_state()
                    value = (s.q, s.qd, s.timestamp)
                elif name == "tcp_pose":
                    value = arm.tcp_pose()
                else:
                    raise ValueError(f"unknown query {name!r}")
                query.send(("ok", value))
            except BaseException as e:  # noqa: BLE001 - sent to the app
                query.send(_fault_tuple(e))

    threading.Thread(target=stop_loop, daemon=True).start()
    threading.Thread(target=query_loop, daemon=True).start()
    cmd.send(("ok", "ready"))
    while True:
        try:
            name, args = cmd.recv()
        except (EOFError, OSError):
            arm.close()
            return
        try:
            result = getattr(arm, name)(*args)
            cmd.send(("ok", result))
        except BaseException as e:  # noqa: BLE001 - sent to the app
            cmd.send(_fault_tuple(e))
        if name == "close":
            return


class UrArmProcess:
    """A UR arm whose ur_rtde runs in a child process. Implements ``Arm``.

    ``sdk_path`` / ``probe_path`` ('module:attribute') replace ur_rtde and the pre-flight probe in
    the child (tests); ``extra_sys_path`` is prepended to the child's ``sys.path``.
    """

    def __init__(self, cfg: ArmConfig, sdk_path: str | None = None, probe_path: str | None = None,
                 use_probe: bool = True, extra_sys_path: list[str] | None = None):
        cfg.check()
        self.cfg = cfg
        self._args = (sdk_path, probe_path, use_probe, list(extra_sys_path or []))
        self._proc: Any = None
        self._cmd: Any = None
        self._query: Any = None
        self._stop: Any = None
        self._cmd_lock = threading.Lock()
        self._query_lock = threading.Lock()
        self._stop_lock = threading.Lock()
        self._executing = threading.Event()
        self.status_reason = "not connected"

    # --- the child ----------------------------------------------------------------------------

    def _alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    def _died(self) -> ArmDisconnected:
        code = self._proc.exitcode if self._proc is not None else None
        how = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
        return ArmDisconnected(f"the UR driver process died ({how}; ur_rtde crashed or was killed)",
                               hint="check the network and the controller, then reconnect (resume)")

    def _start(self) -> None:
        if self._alive():
            return
        ctx = mp.get_context("spawn")  # never fork a process that runs threads
        self._cmd, child_cmd = ctx.Pipe()
        self._query, child_query = ctx.Pipe()
        self._stop, child_stop = ctx.Pipe()
        self._proc = ctx.Process(target=_child_main, name="fitngp-ur", daemon=True,
                                 args=(self.cfg, *self._args, child_cmd, child_query, child_stop))
        self._proc.start()
        for c in (child_cmd, child_query, child_stop):
            c.close()
        self._wait(self._cmd, START_TIMEOUT_S, "start")

    def _wait(self, conn: Any, timeout: float, what: str) -> Any:
        deadline = time.monotonic() + timeout
        while not conn.poll(0.05):
            if not self._alive():
                raise self._died()
            if time.monotonic() > deadline:
                self._kill()
                raise ArmDisconnected(f"the UR driver did not answer '{what}' within {timeout:g} s; "
                                      "its process was stopped", hint="check the network and the controller")
        try:
            reply = conn.recv()
        except (EOFError, OSError) as e:
            raise self._died() from e
        if reply[0] != "ok":
            _raise(reply)
        return reply[1]

    def _call(self, name: str, *args: Any, timeout: float) -> Any:
        with self._cmd_lock:
            if not self._alive():
                raise self._died() if self._proc is not None else ArmDisconnected("the arm is not connected",
                                                                                  hint="connect first")
            self._send(self._cmd, (name, args))
            return self._wait(self._cmd, timeout, name)

    def _ask(self, name: str) -> Any:
        if not self._query_lock.acquire(timeout=QUERY_TIMEOUT_S):
            raise ArmDisconnected(f"the UR driver did not answer '{name}' in time")
        try:
            if not self._alive():
                raise self._died() if self._proc is not None else ArmDisconnected("the arm is not connected",
                                                                                  hint="connect first")
            self._send(self._query, name)
            return self._wait(self._query, QUERY_TIMEOUT_S * 4, name)
        finally:
            self._query_lock.release()

    def _send(self, conn: Any, message: Any) -> None:
        """Send to the child; a child that died since it was last seen alive (ur_rtde crashing
        on a drop) is ArmDisconnected, never a BrokenPipeError."""
        try:
            conn.send(message)
        except (OSError, EOFError) as e:
            if self._proc is not None:
                self._proc.join(timeout=1.0)  # let it finish dying, so the exit code is known
            raise self._died() from e

    def _kill(self) -> None:
        proc = self._proc
        if proc is not None and proc.is_alive():
            proc.kill()
            proc.join(timeout=2.0)

    # --- Arm ----------------------------------------------------------------------------------

    @property
    def is_connected(self) -> bool:
        try:
            return bool(self._alive() and self._ask("is_connected"))
        except DriverFault:
            return False

    def __enter__(self) -> UrArmProcess:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def connect(self) -> None:
        """Start the driver process (if needed) and connect in it; bounded by a timeout, so a
        controller that never answers cannot hang the app. Raises ArmDisconnected / ArmFault."""
        self._start()
        # probe steps + ur_rtde's own waits (script start up to 5 s) + disconnect sleeps
        self._call("connect", timeout=4 * self.cfg.connect_timeout_s + 15.0)

    def close(self) -> None:
        """Stop, disconnect and end the driver process. Safe to call twice; never raises."""
        self.stop()
        try:
            if self._alive():
                self._call("close", timeout=10.0)
        except Exception as e:  # close never raises; a child that died meanwhile is gone anyway
            log.warning("close: %s", e)
        finally:
            if self._proc is not None:
                self._proc.join(timeout=2.0)
                self._kill()
            self._proc = None

    def joint_state(self) -> JointState:
        q, qd, ts = self._ask("joint_state")
        return JointState(q=np.asarray(q, float), qd=np.asarray(qd, float), timestamp=float(ts))

    def joint_positions(self) -> np.ndarray:
        return self.joint_state().q

    def tcp_pose(self) -> np.ndarray:
        return np.asarray(self._ask("tcp_pose"), float)

    def execute(self, trajectory: JointTrajectory) -> None:
        """Blocks until done (bounded by the plan's duration plus the settle time and a margin);
        raises what UrArm raises, or ArmDisconnected when the driver process dies."""
        self._executing.set()
        try:
            self._call("execute", trajectory,
                       timeout=trajectory.duration * 2 + self.cfg.settle_timeout_s + 10.0)
        finally:
            self._executing.clear()

    def recover(self) -> None:
        self._call("recover", timeout=15.0)

    def stop(self) -> None:
        """Stop at once, from any thread: one message on the stop pipe, which the child handles
        even while a move runs. Never raises, never blocks long (≤ 0.15 s).

        It waits (up to 0.1 s) for the child to say the stop was handled: without that, a stop
        sent while idle could reach the child after the next move's command and stop that move.
        """
        try:
            if self._alive() and self._stop_lock.acquire(timeout=0.05):
                try:
                    while self._stop.poll(0):   # answers to earlier stops that timed out
                        self._stop.recv()
                    self._stop.send("stop")
                    if self._stop.poll(0.1):
                        self._stop.recv()
                finally:
                    self._stop_lock.release()
        except Exception as e:  # stop never raises
            log.error("stop failed: %s", e)

    def status(self) -> ArmStatus:
        """Never raises; DISCONNECTED when the driver process is gone or does not answer."""
        try:
            if not self._alive():
                self.status_reason = str(self._died()) if self._proc is not None else "not connected"
                return ArmStatus.DISCONNECTED
            status, self.status_reason = self._ask("status")
            return status
        except Exception as e:
            self.status_reason = str(e)
            return ArmStatus.DISCONNECTED
