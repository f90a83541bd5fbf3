"""The headless runner: the whole job on a :class:`~fitngp.cell.cell.Cell`, with rich progress bars.

The job runs in a worker thread; the main thread only watches, so Ctrl-C (KeyboardInterrupt,
delivered to the main thread) reaches :meth:`Cell.stop` at once: the arm stops first, the stage
ends at its next safe point and the run folder stays resumable (``fitngp run --resume RUN``).
SIGTERM does the same (exit 143 instead of 130). A second Ctrl-C within
:data:`FORCE_WINDOW_S` of the one before does not wait for the safe point: run.json is written
"stopped" again and :class:`ForcedExit` ends the process at once (the stage is cut short and
reruns on resume; a half-written file it leaves is removed then).
"""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path
from typing import Any

from fitngp.cell.cell import Cell
from fitngp.cell.machine import Fault, Stage, State, Transition
from fitngp.cell.progress import LogLine, Progress
from fitngp.cell.report import truth_summary

EXIT_DONE, EXIT_FAILED, EXIT_INTERRUPTED, EXIT_TERMINATED = 0, 1, 130, 143
FORCE_WINDOW_S = 3.0
"""A second interrupt within this many seconds of the first forces the exit."""


class ForcedExit(BaseException):
    """A second interrupt: exit now with ``code`` (the caller releases its locks, then
    ``os._exit``); the arm is stopped and run.json says "stopped"."""

    def __init__(self, code: int):
        super().__init__(code)
        self.code = code


class _Display:
    """Channel listener: one rich progress bar per stage, log lines and transitions above them."""

    def __init__(self, console: Any = None):
        from rich.console import Console
        from rich.progress import BarColumn, TaskProgressColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn
        from rich.progress import Progress as RichProgress

        if console is None:
            console = Console(highlight=False)
            if not console.is_terminal:  # a log file or a pipe: no wrapping at 80 columns
                console = Console(highlight=False, width=240, soft_wrap=True)
        self.console = console
        self.bars = RichProgress(TextColumn("[bold]{task.fields[stage]:<9}"), BarColumn(),
                                 TaskProgressColumn(), TimeElapsedColumn(), TextColumn("eta"),
                                 TimeRemainingColumn(), TextColumn("{task.fields[info]}"),
                                 console=self.console, transient=False)
        self.tasks: dict[str, Any] = {}
        self._printed: dict[str, float] = {}
        self._printed_done: dict[str, bool] = {}
        self._lock = threading.Lock()

    def __call__(self, msg: object) -> None:
        with self._lock:
            if isinstance(msg, Progress):
                self._progress(msg)
            elif isinstance(msg, LogLine):
                style = {"warning": "yellow", "error": "bold red"}.get(msg.level, "")
                self.console.print(f"[{style}]{msg.message}[/]" if style else msg.message, markup=bool(style),
                                   highlight=False)
            elif isinstance(msg, Transition):
                ev = msg.event
                extra = f": {ev.kind}: {ev.cause} — {ev.hint}" if isinstance(ev, Fault) else ""
                self.console.print(f"[dim]cell: {msg.before.value} → {msg.after.value}{extra}[/]")

    def _progress(self, p: Progress) -> None:
        info = "  ".join(_fmt_metric(k, v) for k, v in p.metrics.items() if isinstance(v, (int, float)))
        if p.message:
            info = f"{p.message}  {info}".strip()
        if not self.console.is_terminal:
            # a log file or a pipe: a plain line per stage every few seconds instead of bars
            now = time.monotonic()
            last = self._printed.get(p.stage)
            done = bool(p.n) and p.k >= p.n
            if last is None or now - last >= 10.0 or (done and self._printed_done.get(p.stage) is None):
                self._printed[p.stage] = now
                if done:
                    self._printed_done[p.stage] = True
                pct = f"{100.0 * p.fraction:5.1f}%" if p.n else "     "
                eta = f"  eta {p.eta_s:.0f} s" if p.eta_s is not None and not done else ""
                self.console.print(f"[{p.stage}] {pct}{eta}  {info}", markup=False, highlight=False)
            return
        task = self.tasks.get(p.stage)
        if task is None:
            task = self.bars.add_task(p.stage, total=p.n or None, stage=p.stage, info=info)
            self.tasks[p.stage] = task
        self.bars.update(task, completed=p.k, total=p.n or None, info=info)

    def __enter__(self) -> _Display:
        if self.console.is_terminal:
            self.bars.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.console.is_terminal:
            self.bars.stop()


def _fmt_metric(k: str, v: float) -> str:
    if k == "psnr":
        return f"PSNR {v:.2f} dB"
    if k == "loss":
        return f"loss {v:.4g}"
    if isinstance(v, float):
        return f"{k} {v:.4g}"
    return f"{k} {v}"


class Terminated(KeyboardInterrupt):
    """SIGTERM (a service manager, ``kill``): handled like Ctrl-C, exit code 143."""


def _in_worker(fn: Any, *args: Any) -> tuple[threading.Thread, dict, threading.Event]:
    box: dict[str, Any] = {}
    done = threading.Event()

    def target() -> None:
        try:
            box["result"] = fn(*args)
        except BaseException as e:  # handed to the main thread
            box["error"] = e
        finally:
            done.set()

    t = threading.Thread(target=target, name="fitngp-cell", daemon=True)
    t.start()
    return t, box, done


def _wait(cell: Cell, done: threading.Event, console: Any) -> str | None:
    """Wait for the worker; Ctrl-C or SIGTERM stops the arm, and the wait goes on until the stage
    has reached its safe point. Returns None, ``"interrupt"`` or ``"terminate"``.

    The worker's own ``done`` event is what ends the wait, never ``Thread.is_alive()``: on
    CPython 3.11 a ``join(timeout)`` that Ctrl-C interrupts can mark the still-running thread as
    stopped, and the devices would then be closed under a running stage."""
    why: str | None = None
    first = 0.0

    def on_interrupt(e: KeyboardInterrupt) -> None:
        nonlocal why, first
        if why is None:
            first = time.monotonic()
            why = "terminate" if isinstance(e, Terminated) else "interrupt"
            what = "SIGTERM" if why == "terminate" else "Ctrl-C"
            cell.stop()  # the arm first, before any printing
            state = getattr(cell, "state", None)
            stage = f" ({state.value})" if state is not None else ""
            console.print(f"[bold yellow]{what}: stopping the arm{stage}; the stage stops at its next safe "
                          f"point and the run folder stays resumable (Ctrl-C again within {FORCE_WINDOW_S:g} s: "
                          "exit at once)[/]")
        elif time.monotonic() - first <= FORCE_WINDOW_S:  # within the window of the one before
            cell.stop()  # again: the arm stays stopped and run.json says "stopped"
            run = getattr(cell, "run_dir", None)
            resume = f"; resume with: fitngp run --headless --resume {run}" if run else ""
            console.print(f"[bold yellow]second interrupt: exiting now without waiting for the safe point; "
                          f"the run folder is resumable{resume}[/]")
            raise ForcedExit(EXIT_TERMINATED if why == "terminate" else EXIT_INTERRUPTED)
        else:
            first = time.monotonic()
            console.print(f"[yellow]still stopping: waiting for the stage to reach a safe point (Ctrl-C again "
                          f"within {FORCE_WINDOW_S:g} s: exit at once)[/]")

    while not done.is_set():
        try:
            done.wait(0.2)
            continue
        except KeyboardInterrupt as first_signal:
            pending: KeyboardInterrupt | None = first_signal
        while pending is not None:  # a signal while one is handled is the next one, not an escape
            handling, pending = pending, None
            try:
                on_interrupt(handling)
            except KeyboardInterrupt as again:
                pending = again
    return why


def _on_sigterm(signum: int, frame: Any) -> None:
    raise Terminated()


def run_headless(cell: Cell, resume_dir: Path | None = None, stage: Stage = Stage.SCAN, console: Any = None) -> int:
    """Connect, run the job, print the results (and errors vs the truth in sim). Returns the exit code."""
    import logging

    # the channel's lines are shown by the display; without a handler Python's last-resort one
    # would print its warnings a second time
    chan_log = logging.getLogger("fitngp.cell.progress")
    null = logging.NullHandler()
    chan_log.addHandler(null)
    display = _Display(console)
    con = display.console
    unsub = cell.channel.subscribe(display)
    why: str | None = None
    forced = False
    old_term = None
    if threading.current_thread() is threading.main_thread():
        old_term = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        with display:
            _t, box, done = _in_worker(cell.connect)
            why = _wait(cell, done, con)
            if "error" in box:
                raise box["error"]
            if cell.state is not State.READY:
                return _finish(cell, con, why)
            _t, box, done = _in_worker(cell.run_job, stage, resume_dir)
            why = _wait(cell, done, con) or why
            if "error" in box:
                raise box["error"]
        return _finish(cell, con, why)
    except ForcedExit:
        forced = True
        raise
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        unsub()
        chan_log.removeHandler(null)
        if forced:  # the stage still runs: leave its devices alone (the arm is stopped), free the run
            cell.release_run()
        else:
            cell.close()


def _finish(cell: Cell, con: Any, why: str | None) -> int:
    state = cell.state
    where = f" (run folder {cell.run_dir})" if cell.run_dir else ""
    if state is State.DONE:
        print_results(cell.results, con)
        print_truth_summary(cell.run_dir, con)
        con.print(f"done{where}: poses.json, overlays/ and report.md are written")
        return EXIT_DONE
    resume = f"  resume with: fitngp run --headless --resume {cell.run_dir}" if cell.run_dir else ""
    if state is State.FAULT:
        f = cell.machine.last_fault
        con.print(f"[bold red]FAULT[/]{where}: {f.kind}: {f.cause}" if f else f"[bold red]FAULT[/]{where}")
        if f and f.hint:
            con.print(f"what to do: {f.hint}")
        if resume:
            con.print(resume)
        return EXIT_FAILED
    con.print(f"the job ended {state.value}{where}")
    if resume:
        con.print(resume)
    if why == "terminate":
        return EXIT_TERMINATED
    return EXIT_INTERRUPTED if why or state is State.STOPPED else EXIT_FAILED


def print_results(objects: list[dict], con: Any) -> None:
    """A table of the fitted objects; with errors vs the truth where poses.json has them."""
    from rich.table import Table

    if not objects:
        con.print("no objects found")
        return
    has_err = any("error" in o for o in objects)
    table = Table(title="fitted objects (base frame)")
    for col in ("name", "model", "x mm", "y mm", "z mm", "fitness", "margin"):
        table.add_column(col, justify="right" if col not in ("name", "model") else "left")
    if has_err:
        table.add_column("err mm", justify="right")
        table.add_column("err deg", justify="right")
    worst_t = worst_r = 0.0
    for o in objects:
        pos = o.get("position_m") or [row[3] for row in o["base_T_obj"][:3]]
        row = [str(o.get("name", "")), str(o.get("model", "")), *(f"{1000 * v:.1f}" for v in pos),
               f"{o.get('fitness', float('nan')):.3f}", f"{o.get('margin', float('nan')):.3f}"]
        if has_err:
            e = o.get("error") or {}
            te, re_ = e.get("translation_mm"), e.get("rotation_deg")
            row += ["-" if te is None else f"{te:.2f}", "-" if re_ is None else f"{re_:.2f}"]
            worst_t = max(worst_t, te or 0.0)
            worst_r = max(worst_r, re_ or 0.0)
        table.add_row(*row)
    con.print(table)
    if has_err:
        con.print(f"worst error vs ground truth: {worst_t:.2f} mm, {worst_r:.2f}° (symmetry-aware)")


def print_truth_summary(run_dir: Path | None, con: Any) -> None:
    """In sim: how many of the true objects were found, which were missed, which results match none."""
    import json

    if run_dir is None or not (Path(run_dir) / "fit_report.json").is_file():
        return
    truth = json.loads((Path(run_dir) / "fit_report.json").read_text(encoding="utf-8")).get("truth")
    if truth:
        con.print(truth_summary(truth), markup=False, highlight=False)
