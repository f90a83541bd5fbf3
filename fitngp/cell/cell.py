"""The cell: drivers + state machine + pipeline + run folders + fault policy, one object.

The operator UI, the headless runner and the demo all drive the same :class:`Cell`. Blocking
calls (:meth:`Cell.connect`, :meth:`Cell.run_job`, :meth:`Cell.resume`,
:meth:`Cell.run_calibration`) run in a worker thread; :meth:`Cell.stop`, :meth:`Cell.pause`
and :meth:`Cell.abort` are immediate and thread-safe (the UI thread, a signal handler).

Fault policy (HARDWARE.md): a typed driver fault (protective stop, e-stop, lost or stale
connection, camera timeout) stops the arm, persists the run's status (every captured frame is
already on disk: the scan writes incrementally), and moves the machine to ``fault`` with the
cause and a hint. :meth:`Cell.resume` checks the arm first — a protective stop or an e-stop is
never cleared by software, so resume refuses until the operator has cleared it — reconnects what
was lost, then re-enters the interrupted stage, which re-reads the arm's actual joints and
re-plans; nothing is replayed.

Stop: ``arm.stop()`` first, then the machine's ``Stop`` event; the running stage sees
``should_stop()`` at its next check (or its move fails because the arm stopped) and returns;
the cell stays ``stopped`` and :meth:`resume` continues from what is on disk.
"""

from __future__ import annotations

import logging
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fitngp.cell.machine import (
    ACTIVE,
    STAGE_STATE,
    STATE_STAGE,
    Abort,
    CellMachine,
    Connect,
    Fault,
    Pause,
    Resume,
    Stage,
    StageFinished,
    Start,
    State,
    Stop,
    Transition,
    TransitionError,
)
from fitngp.cell.pipeline import Pipeline, StageContext, StageStopped
from fitngp.cell.progress import Channel, LogLine, Progress
from fitngp.cell.runs import JOB_STAGES, RunFolder, RunLock
from fitngp.drivers.base import Arm, ArmStatus, Camera, DriverFault, Gripper

log = logging.getLogger(__name__)

_WAITING = (State.PAUSED, State.FAULT, State.STOPPED)


class Cell:
    """The robot cell. See the module docstring for the threading model and the fault policy."""

    def __init__(self, config: Any, *, arm: Arm, camera: Camera, gripper: Gripper | None = None,
                 channel: Channel | None = None, runs_dir: Path | None = None, pipeline: Pipeline | None = None,
                 sim_world: Any = None):
        self.config = config
        self.arm = arm
        self.camera = camera
        self.gripper = gripper
        self.channel = channel or Channel()
        self.machine = CellMachine()
        self.pipeline = pipeline or Pipeline()
        self.sim_world = sim_world if sim_world is not None else getattr(arm, "world", None)
        self.runs_dir = Path(runs_dir) if runs_dir is not None else Path(config.cell.runs_dir)
        self.run: RunFolder | None = None
        self.resumable: RunFolder | None = None
        """A run from disk that ``r`` continues (``fitngp run --resume``, or the latest unfinished run)."""
        self.results: list[dict] = []
        self.last_image: Path | None = None
        self.last_error: str | None = None
        self._lock = threading.RLock()
        self._stop_ev = threading.Event()
        self._pause_ev = threading.Event()
        self._abort_ev = threading.Event()
        self._busy = threading.Lock()  # one blocking job at a time
        self._wizard_halted = False  # a wizard step ended in STOPPED / FAULT: clear it, never resume it
        self._last_logged: dict[str, float] = {}
        self._run_lock: RunLock | None = None  # the run folder this cell writes: one job on it at a time
        self.machine.subscribe(self.channel.publish)
        self._unsub = self.channel.subscribe(self._on_message)

    # --- construction -----------------------------------------------------------------------

    @classmethod
    def from_config(cls, config: Any, sim: bool = False, scene: str | None = None, **kw: Any) -> Cell:
        """The cell on the configured drivers (``sim=True``: the simulated arm and camera)."""
        from fitngp.options import with_overrides

        if sim:
            config = with_overrides(config, arm={"driver": "sim"}, camera={"driver": "sim"})
            if config.gripper.driver != "none":
                config = with_overrides(config, gripper={"driver": "sim"})
        if scene:
            config = with_overrides(config, sim={"scene": scene})
        from fitngp.cell.drivers import build_drivers

        arm, camera, gripper = build_drivers(config)
        return cls(config, arm=arm, camera=camera, gripper=gripper, **kw)

    # --- properties -------------------------------------------------------------------------

    @property
    def state(self) -> State:
        return self.machine.state

    @property
    def run_dir(self) -> Path | None:
        return self.run.root if self.run is not None else None

    # --- blocking commands (worker thread) ---------------------------------------------------

    def connect(self) -> None:
        """Connect the devices (IDLE → CONNECTING → READY, or FAULT with the cause)."""
        with self._job():
            with self._lock:
                self.machine.handle(Connect())
                self._clear_requests()
            self._drive()

    def run_job(self, stage: Stage = Stage.SCAN, resume_dir: Path | None = None) -> State:
        """Run the job from ``stage`` until DONE, FAULT, STOPPED or PAUSED; returns the final state.

        Without ``resume_dir`` a new run folder is created. With it, the job continues in that
        folder: at its first unfinished stage when ``stage`` is SCAN (the default), else it reruns
        ``stage`` and everything after it on the saved data.
        """
        with self._job():
            if resume_dir is not None:
                run = RunFolder.open(resume_dir)
                self._hold(run)
                removed = run.remove_orphans()
                if removed:
                    self.channel.log(f"removed {len(removed)} half-written file(s) an interrupted job left: "
                                     + ", ".join(str(p.relative_to(run.root)) for p in removed[:5])
                                     + (" …" if len(removed) > 5 else ""))
                if stage is Stage.SCAN or stage not in JOB_STAGES:
                    nxt = run.next_stage()
                    stage = nxt if nxt is not None else Stage.FIT
                run.reset_from(stage)
            else:
                if stage is not Stage.SCAN and stage in JOB_STAGES and self.run is not None:
                    run = self.run  # rerun a later stage of the current run
                    run.reset_from(stage)
                else:
                    run = None
            with self._lock:
                if not self.machine.allowed(Start(stage)):  # refuse before anything happens
                    raise TransitionError(self.state, Start(stage))
                if run is None:
                    run = RunFolder.create(self.runs_dir, self.config)
                    self._hold(run)
                self.run = run
                self.machine.handle(Start(stage))
                self.results = []
                self.resumable = None  # a new run (or this one) replaces what was on offer
                self._clear_requests()
            self.run.set(state=self.state.value)
            self.channel.log(f"run folder {self.run.root}")
            self._record_hand_eye()
            self._log({"kind": "job", "start": stage.value, "resumed": resume_dir is not None})
            return self._drive()

    def _hold(self, run: RunFolder) -> None:
        """Take ``run``'s lock (InputError naming the holder when another job has it); the run held
        before is released."""
        if self._run_lock is not None and self._run_lock.path.parent == run.root:
            return
        lock = RunLock(run.root).acquire(reentrant=True)
        if lock.took_over is not None:
            self.channel.log(lock.took_over_line() or "", "warning")
        if self._run_lock is not None:
            self._run_lock.release()
        self._run_lock = lock

    def offer_run(self, run_dir: str | Path | None) -> RunFolder | None:
        """Make ``run_dir`` (a run folder on disk) the run that :meth:`resume` continues from a
        resting state; None withdraws the offer. The run is shown as the cell's run until then."""
        with self._lock:
            if run_dir is None:
                self.resumable = None
                return None
            run = RunFolder.open(run_dir)
            self.resumable = run
            if self.state not in ACTIVE and self.state not in _WAITING:
                self.run = run
            return run

    def open_results(self, run_dir: str | Path) -> list[dict]:
        """Show a finished run from disk: its folder becomes the cell's run, its poses its results."""
        with self._lock:
            if self.state in ACTIVE or self.state in _WAITING:
                raise TransitionError(self.state, "open", "a job holds the cell: its results come when it ends")
            self.run = RunFolder.open(run_dir)
            self._load_results()
            return self.results

    def resume(self) -> State:
        """Continue a paused, faulted or stopped job: check the devices (a protective stop or an
        e-stop must be cleared by the operator first), reconnect what was lost, then re-enter the
        interrupted stage, which re-reads the arm's joints and re-plans.

        From IDLE, READY or DONE with a run on offer (:meth:`offer_run`): connect if needed, then
        continue that run in its folder at its first unfinished stage."""
        if self.resumable is not None and self.state in (State.IDLE, State.READY, State.DONE):
            return self._resume_offered(self.resumable)
        with self._job():
            with self._lock:
                reason = self.refusal("resume", in_job=True)
                if reason is not None:
                    raise TransitionError(self.state, Resume(), reason)
            refusal = self._devices_ready()
            if refusal is not None:
                self.channel.log(f"cannot resume: {refusal}", "error")
                self._log({"kind": "resume_refused", "reason": refusal})
                return self.state
            with self._lock:
                self._clear_requests()
                self.machine.handle(Resume())
            self._log({"kind": "resume", "state": self.state.value})
            return self._drive()

    def hand_eye(self) -> Any:
        """The hand-eye a job started now would use (:func:`fitngp.cell.hand_eye.hand_eye_in_use`);
        None when the config names a file that cannot be read (the scan then fails and says why)."""
        from fitngp.cell.hand_eye import hand_eye_in_use
        from fitngp.errors import InputError

        try:
            return hand_eye_in_use(self.config)
        except InputError as e:
            self.last_error = str(e)
            return None

    def _record_hand_eye(self) -> None:
        """Which hand-eye this run's camera poses come from: in run.json (``hand_eye``) and the log.
        A resumed run keeps the record of its first start (its scan was posed with that one)."""
        run = self.run
        if run is None or run.meta.get("hand_eye"):
            return
        used = self.hand_eye()
        if used is None:
            self.channel.log(f"the hand-eye cannot be read: {self.last_error}", "error")
            return
        run.set(hand_eye=used.as_dict())
        self.channel.log(used.line(), "warning" if used.nominal else "info")

    def _resume_offered(self, run: RunFolder) -> State:
        if self.state is State.IDLE:
            self.connect()
            if self.state is not State.READY:
                return self.state
        self.resumable = None
        try:
            return self.run_job(resume_dir=run.root)
        except TransitionError:
            self.resumable = run
            raise

    def run_calibration(self) -> State:
        """Run the calibration flow (READY → CALIBRATING → READY, or FAULT/STOPPED/PAUSED)."""
        with self._job():
            with self._lock:
                if not self.machine.allowed(Start(Stage.CALIBRATE)):
                    raise TransitionError(self.state, Start(Stage.CALIBRATE))
                if self.run is None:
                    self.run = RunFolder.create(self.runs_dir, self.config)
                self._clear_requests()
                self.machine.handle(Start(Stage.CALIBRATE))
            return self._drive()

    def run_wizard_step(self, flow: Any, step: str, update: Callable[[Any], None]) -> Any:
        """Run one calibration-wizard step (``flow.run_step(step, update)``) under the cell's
        authority over motion, and return its result.

        A wizard step moves the arm (capture) or changes the simulated table (the board goes on
        it), so it runs like a stage: only from READY (or DONE), as READY → CALIBRATING → READY,
        one job at a time, with STOP, abort and the fault policy of every stage. Anywhere else it
        raises :class:`TransitionError` before the flow is called. A driver fault leaves the cell
        in FAULT, a STOP in STOPPED (the wizard's ``a`` clears either; the step is then repeated,
        never resumed); any other failure (the board not found, too few views) ends the step and
        the cell is READY again. The failure is raised again for the wizard to show.
        """
        with self._job():
            with self._lock:
                reason = self.refusal("calibrate", in_job=True)
                if reason is not None:
                    raise TransitionError(self.state, Start(Stage.CALIBRATE), reason)
                self._clear_requests()
                self.machine.handle(Start(Stage.CALIBRATE))
                self._wizard_halted = False
            try:
                result = flow.run_step(step, update)
            except DriverFault as e:
                self._on_fault(Stage.CALIBRATE, e)
                self._wizard_halted = self.state in _WAITING
                raise
            except Exception:
                with self._lock:
                    if self.state in ACTIVE:
                        try:
                            self.arm.stop()
                        except Exception:
                            log.exception("arm.stop() raised")
                        self.machine.handle(Abort())  # not a device fault: the step failed, the cell is ready
                    self._wizard_halted = self.state in _WAITING
                raise
            with self._lock:
                if self._stop_ev.is_set() or self.state is not State.CALIBRATING:
                    self._wizard_halted = self.state in _WAITING
                elif self._abort_ev.is_set():
                    self.machine.handle(Abort())
                else:
                    self._finish(Stage.CALIBRATE)
            return result

    @property
    def worker_running(self) -> bool:
        """A blocking call (a job, a stage, a wizard step, connect) is still running in its thread."""
        return self._busy.locked()

    def pending(self) -> tuple[str, str] | None:
        """A request that waits for the running stage's safe point: ``("pausing" | "stopping" |
        "aborting", stage name)``; None when nothing waits. A STOP halts the arm at once, but the
        stage's thread ends at its next check (a field training step, a fit batch)."""
        with self._lock:
            if not self._busy.locked():
                return None
            state = self.state
            if state in ACTIVE:
                stage = STATE_STAGE[state].value
                if self._abort_ev.is_set():
                    return ("aborting", stage)
                if self._stop_ev.is_set():
                    return ("stopping", stage)
                if self._pause_ev.is_set():
                    return ("pausing", stage)
                return None
            if state is State.CONNECTING or not (self._stop_ev.is_set() or self._abort_ev.is_set()):
                return None
            rt = self.machine.resume_to
            stage = STATE_STAGE[rt].value if rt in STATE_STAGE else "running"
            return ("stopping" if self._stop_ev.is_set() and state is State.STOPPED else "aborting", stage)

    def refusal(self, command: str, *, in_job: bool = False) -> str | None:
        """Why ``command`` cannot act now, in words for the operator; None when it can.

        ``command``: ``connect``, ``run_job`` (start), ``resume``, ``pause``, ``abort`` or
        ``calibrate`` (open the calibration wizard or run one of its steps). This is the one
        place the UI and the headless runner ask before sending a command; the commands
        themselves check again under the cell's lock (with ``in_job=True``: the caller holds the
        one-job-at-a-time guard itself).
        """
        state = self.state
        event = {"connect": Connect(), "run_job": Start(Stage.SCAN), "resume": Resume(), "pause": Pause(),
                 "abort": Abort(), "calibrate": Start(Stage.CALIBRATE)}.get(command)
        if event is None:
            raise ValueError(f"unknown cell command {command!r}")
        waits_for_worker = command in ("connect", "run_job", "resume", "calibrate")
        resting = state not in ACTIVE and state is not State.CONNECTING
        if waits_for_worker and not in_job and self._busy.locked() and resting:
            return f"the cell is {state.value} and its stage is still ending: wait until it has stopped"
        if command == "calibrate" and state is State.IDLE:
            return "the cell is not connected: connect first (c)"
        if command == "resume" and self.resumable is not None and state in (State.IDLE, State.READY, State.DONE):
            return None
        if command == "resume" and self._wizard_halted and self.machine.resume_to is State.CALIBRATING:
            return ("a calibration step was interrupted: clear it in the calibration wizard (a) and repeat "
                    "the step; calibration is never resumed half-way")
        if self.machine.allowed(event):
            return None
        if command == "calibrate":
            if state in ACTIVE or state in _WAITING:
                what = "a calibration step" if state is State.CALIBRATING else "a job"
                return (f"the cell is {state.value}: calibration moves the arm and changes the table, so it "
                        f"starts only from READY; {what} holds the arm now — let it finish, or abort it (a)")
            return f"calibration starts only from READY; the cell is {state.value}"
        if command == "connect":
            return f"already connected: the cell is {state.value}"
        if command == "run_job":
            if state is State.IDLE:
                return "the cell is not connected: connect first (c)"
            return f"a job starts only from READY or DONE; the cell is {state.value}"
        if command == "resume":
            return f"nothing to resume: the cell is {state.value}"
        if command == "pause":
            return f"nothing runs to pause: the cell is {state.value}"
        return f"nothing to abort: the cell is {state.value}"

    # --- immediate commands (any thread) ----------------------------------------------------

    def stop(self) -> None:
        """Stop the arm now, then tell the machine; the running stage ends at its next check."""
        try:
            self.arm.stop()  # first, before any bookkeeping; never raises by contract
        except Exception:  # a driver breaking its contract must not keep the stop from the machine
            log.exception("arm.stop() raised")
        with self._lock:
            self._stop_ev.set()
            self.machine.handle(Stop())
        if self.run is not None:
            self._safe_mark_run(self.run)

    def pause(self) -> None:
        """Ask the running stage to pause at its next safe point (between views / training steps)."""
        with self._lock:
            if not self.machine.allowed(Pause()):
                raise TransitionError(self.state, Pause())
            self._pause_ev.set()
        self.channel.log("pause requested: the stage pauses at its next safe point")

    def abort(self) -> None:
        """End the job, keep what is on disk. A running stage is asked to end (and the arm stops)."""
        with self._lock:
            if not self.machine.allowed(Abort()):
                raise TransitionError(self.state, Abort(), self.refusal("abort") or "")
            calibrating = State.CALIBRATING in (self.state, self.machine.resume_to)
            if self.state in ACTIVE:
                self._abort_ev.set()
                running = True
            else:
                self.machine.handle(Abort())
                running = False
                if not self._busy.locked():
                    # nothing runs: the stop/pause requests of the ended job must not block the next
                    # step (e.g. a wizard step repeated after a STOP)
                    self._clear_requests()
        if running:
            try:
                self.arm.stop()
            except Exception:
                log.exception("arm.stop() raised")
        self.channel.log("calibration step ended; the previous calibration files are unchanged" if calibrating
                         else "job aborted; the run folder keeps what was done")

    def close(self) -> None:
        """Stop the arm and release every device (safe to call twice)."""
        if self.state in ACTIVE:
            self.stop()
        for dev in (self.arm, self.camera, self.gripper):
            if dev is None:
                continue
            try:
                dev.close()
            except Exception:
                log.exception("closing %r failed", dev)
        self.release_run()
        self._unsub()

    def release_run(self) -> None:
        """Give up the run folder's lock (:meth:`close` does; a forced exit does only this)."""
        if self._run_lock is not None:
            self._run_lock.release()
            self._run_lock = None

    # --- internals --------------------------------------------------------------------------

    class _JobGuard:
        def __init__(self, cell: Cell):
            self.cell = cell

        def __enter__(self) -> None:
            if not self.cell._busy.acquire(blocking=False):
                raise TransitionError(self.cell.state, "job", f"the cell is {self.cell.state.value} and another "
                                      "job or stage is still running: wait until it has ended")

        def __exit__(self, *exc: object) -> None:
            self.cell._busy.release()

    def _job(self) -> Cell._JobGuard:
        return Cell._JobGuard(self)

    def _clear_requests(self) -> None:
        self._stop_ev.clear()
        self._pause_ev.clear()
        self._abort_ev.clear()

    def _should_stop(self) -> bool:
        return self._stop_ev.is_set() or self._pause_ev.is_set() or self._abort_ev.is_set()

    def _devices_ready(self) -> str | None:
        """None when the devices can continue; else why not. Reconnects lost connections."""
        try:
            status = self.arm.status()
        except Exception as e:  # status() must not raise; treat as lost
            status = ArmStatus.DISCONNECTED
            log.warning("arm.status() raised: %s", e)
        if status is ArmStatus.PROTECTIVE_STOP:
            return "the arm is still in a protective stop: clear it on the teach pendant, then resume"
        if status is ArmStatus.EMERGENCY_STOP:
            return "the emergency stop is still pressed: release it, power the arm on, then resume"
        wanted = self.machine.resume_to
        if wanted is State.CONNECTING:
            return None  # the connect stage itself reconnects
        for name, dev in (("arm", self.arm), ("camera", self.camera), ("gripper", self.gripper)):
            if dev is None:
                continue
            needs = not getattr(dev, "is_connected", True) or (name == "arm" and status is ArmStatus.DISCONNECTED)
            if needs:
                try:
                    self.channel.log(f"reconnecting the {name}")
                    if name == "arm" and getattr(dev, "is_connected", False):
                        dev.close()
                    dev.connect()
                except DriverFault as e:
                    return f"the {name} does not answer: {e}"
        return None

    def _drive(self) -> State:
        """Run stages while the machine is in a stage state; return the state it rests in."""
        while True:
            with self._lock:
                state = self.machine.state
                if state not in ACTIVE and state is not State.CONNECTING:
                    break
                stage = STATE_STAGE[state]
            self._run_stage(stage)
        final = self.machine.state
        if final is State.DONE:
            self._load_results()
            if self.run is not None and self.run.poses_path.is_file():
                try:  # again, now that every stage is marked done
                    from fitngp.cell.report import write_report

                    write_report(self.run, self.config)
                except Exception:
                    log.exception("could not rewrite report.md")
        if self.run is not None:
            self._safe_mark_run(self.run)
        return final

    def _run_stage(self, stage: Stage) -> None:
        run = self.run
        if run is not None and stage in JOB_STAGES and run.is_done(stage):
            with self._lock:
                if not self._stop_ev.is_set():
                    self._finish(stage)
            return
        fn = self.pipeline[stage]
        ctx = StageContext(self.config, run, self.arm, self.camera, self.gripper, self.channel, stage,
                           should_stop=self._should_stop, sim_world=self.sim_world)
        self.channel.reset_stage(stage.value)
        if run is not None and stage in JOB_STAGES:
            run.mark(stage, "running")
        t0 = time.time()
        try:
            complete = bool(fn(ctx))
        except StageStopped as e:  # the stage's own way to its safe point after a request
            log.info("stage %s: %s", stage.value, e)
            complete = False
        except DriverFault as e:
            self._on_fault(stage, e)
            return
        except Exception as e:
            if self._stop_ev.is_set() or self._abort_ev.is_set():  # a consequence of our own stop
                log.info("stage %s ended after a stop: %s", stage.value, e)
                complete = False
            else:
                self._on_error(stage, e)
                return
        elapsed = time.time() - t0
        with self._lock:
            if complete and run is not None and stage in JOB_STAGES:
                run.mark(stage, "done", seconds=round(elapsed, 2))
            elif run is not None and stage in JOB_STAGES:
                run.mark(stage, "interrupted", seconds=round(elapsed, 2))
            if self._stop_ev.is_set():
                return  # already STOPPED (stop() moved the machine); resume continues
            if self._abort_ev.is_set():
                self.machine.handle(Abort())
                return
            if complete:
                self._finish(stage)
                if self._pause_ev.is_set() and self.machine.allowed(Pause()):
                    self.machine.handle(Pause())  # pause before the next stage starts
                return
            if self._pause_ev.is_set():
                self.machine.handle(Pause())
                return
            # returned early with no request: treat as a fault, never as success
            self.machine.handle(Fault(f"the {stage.value} stage ended before finishing", "see log.jsonl; resume "
                                      "continues from what is on disk", "error"))

    def _finish(self, stage: Stage) -> None:
        self.machine.handle(StageFinished(stage))

    def _on_fault(self, stage: Stage, e: DriverFault) -> None:
        try:
            self.arm.stop()
        except Exception:
            log.exception("arm.stop() raised")
        cause = str(e).split(" — ")[0]
        hint = getattr(e, "hint", "") or ""
        kind = type(e).__name__
        with self._lock:
            requested = self._stop_ev.is_set() or self._abort_ev.is_set()  # the fault is our own stop's echo
            if self.run is not None and stage in JOB_STAGES:
                if requested:
                    self.run.mark(stage, "interrupted", cause=cause)
                else:
                    self.run.mark(stage, "fault", fault=kind, cause=cause)
            if self._stop_ev.is_set():
                self.channel.log(f"{stage.value} ended by the stop ({kind}: {cause})")
                return
            if self._abort_ev.is_set():
                self.machine.handle(Abort())
                return
            self.last_error = f"{kind}: {cause}"
            self.channel.log(f"FAULT during {stage.value}: {kind}: {cause}. {hint}", "error")
            self.machine.handle(Fault(cause, hint, kind))

    def _on_error(self, stage: Stage, e: Exception) -> None:
        try:
            self.arm.stop()
        except Exception:
            log.exception("arm.stop() raised")
        tb = traceback.format_exc()
        kind = type(e).__name__
        with self._lock:
            self.last_error = f"{kind}: {e}"
            if self.run is not None:
                if stage in JOB_STAGES:
                    self.run.mark(stage, "fault", fault=kind, cause=str(e))
                self._log({"kind": "error", "stage": stage.value, "error": f"{kind}: {e}", "traceback": tb})
            self.channel.log(f"the {stage.value} stage failed: {kind}: {e}", "error")
            hint = getattr(e, "hint", "") or ("see the run's log.jsonl; fix the cause, then resume (the stage "
                                              "reruns on the saved data)")
            self.machine.handle(Fault(f"{stage.value} failed: {kind}: {e}", hint, "error"))

    def _load_results(self) -> None:
        import json

        if self.run is not None and self.run.poses_path.is_file():
            self.results = list(json.loads(self.run.poses_path.read_text(encoding="utf-8")).get("objects", []))

    def _safe_mark_run(self, run: RunFolder) -> None:
        try:
            fault = self.machine.last_fault
            run.set(state=self.state.value,
                    resume_to=self.machine.resume_to.value if self.machine.resume_to else None,
                    fault=None if fault is None else {"cause": fault.cause, "hint": fault.hint, "kind": fault.kind})
        except Exception:
            log.exception("could not update run.json")

    def _log(self, record: dict) -> None:
        if self.run is not None:
            try:
                self.run.log(record)
            except OSError:
                log.exception("could not write the run log")

    def _on_message(self, msg: object) -> None:
        """Every channel message into the run's structured log (progress throttled to 1/s per stage)."""
        if isinstance(msg, Progress):
            if msg.image:
                self.last_image = Path(msg.image)
            now = time.time()
            if msg.n and msg.k < msg.n and now - self._last_logged.get(msg.stage, 0.0) < 1.0:
                return
            self._last_logged[msg.stage] = now
            self._log({"kind": "progress", "stage": msg.stage, "k": msg.k, "n": msg.n, "message": msg.message,
                       "eta_s": msg.eta_s, "metrics": msg.metrics, "image": msg.image})
        elif isinstance(msg, LogLine):
            self._log({"kind": "log", "level": msg.level, "message": msg.message})
        elif isinstance(msg, Transition):
            ev = msg.event
            rec: dict[str, Any] = {"kind": "transition", "before": msg.before.value, "event": type(ev).__name__,
                                   "after": msg.after.value}
            if isinstance(ev, Fault):
                rec.update(cause=ev.cause, hint=ev.hint, fault=ev.kind)
            elif isinstance(ev, (Start, StageFinished)):
                rec["stage"] = ev.stage.value
            self._log(rec)


__all__ = ["Cell", "State", "Stage", "STAGE_STATE", "TransitionError"]
