"""Ctrl-C and SIGTERM in the headless runner: the arm stops, and the runner waits for the stage to
reach its safe point before anything is closed (CPython 3.11's interrupted ``Thread.join`` marks a
running thread as stopped; the runner must not trust it)."""

from __future__ import annotations

import io
import os
import signal
import threading
import time

import pytest
from rich.console import Console

from fitngp.cell import headless


class StubCell:
    def __init__(self) -> None:
        self.stopped_at: float | None = None

    def stop(self) -> None:
        self.stopped_at = time.monotonic()


def _signal_after(delay: float, sig: int) -> None:
    threading.Timer(delay, os.kill, (os.getpid(), sig)).start()


@pytest.mark.parametrize("sig, why", [(signal.SIGINT, "interrupt"), (signal.SIGTERM, "terminate")])
def test_the_wait_outlives_the_signal_until_the_stage_has_ended(sig, why):
    cell = StubCell()
    finished: list[float] = []

    def stage() -> str:
        t0 = time.monotonic()
        while cell.stopped_at is None and time.monotonic() - t0 < 10:
            time.sleep(0.01)
        time.sleep(0.5)  # the stage's way to its next safe point after the stop
        finished.append(time.monotonic())
        return "ok"

    old_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    old_term = signal.signal(signal.SIGTERM, headless._on_sigterm)
    try:
        _t, box, done = headless._in_worker(stage)
        _signal_after(0.2, sig)
        got = headless._wait(cell, done, Console(file=io.StringIO()))
    finally:
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
    assert got == why
    assert cell.stopped_at is not None  # the arm was stopped at the signal
    assert finished and box.get("result") == "ok"  # and the wait lasted until the stage ended


def test_sigterm_ends_a_job_with_exit_143_and_a_resumable_run(tmp_path):
    from test_tui_fakecell import fake_cell

    from fitngp.cell.machine import State

    cell = fake_cell(tmp_path / "runs", period=0.01, move_steps=20, views=30)
    out = io.StringIO()
    _signal_after(1.0, signal.SIGTERM)
    code = headless.run_headless(cell, console=Console(file=out, width=120))
    assert code == 143
    assert cell.state is State.STOPPED
    text = out.getvalue()
    assert "SIGTERM: stopping the arm" in text and "--resume" in text
    assert '"state": "stopped"' in (cell.run_dir / "run.json").read_text()


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_second_signal_within_3_s_forces_the_exit_without_waiting_for_the_stage(sig, code):
    cell = StubCell()
    release = threading.Event()

    def stage() -> str:  # a stage that would take its time to reach its safe point
        release.wait(10)
        return "ok"

    old_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    old_term = signal.signal(signal.SIGTERM, headless._on_sigterm)
    out = io.StringIO()
    try:
        _t, box, done = headless._in_worker(stage)
        _signal_after(0.2, sig)
        _signal_after(0.6, sig)
        t0 = time.monotonic()
        with pytest.raises(headless.ForcedExit) as forced:
            headless._wait(cell, done, Console(file=out, width=200))
        assert time.monotonic() - t0 < 5  # it did not wait for the stage
    finally:
        release.set()
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
    assert forced.value.code == code
    assert cell.stopped_at is not None
    assert "second interrupt: exiting now" in out.getvalue()
