"""The cell's machinery with small in-test fakes: run folders, stage order, the fault policy,
stop / pause / abort, resume (in the same cell and from a run folder, as `--resume` does).

The fakes are deliberately tiny (6 views, 20 "training" steps) so the whole module runs in
about a second; the real parts are exercised in tests/test_cell_sim.py.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from fitngp.cell.cell import Cell
from fitngp.cell.machine import Fault, Stage, State, Stop, Transition, TransitionError
from fitngp.cell.pipeline import Pipeline, StageContext
from fitngp.cell.runs import RunFolder
from fitngp.config import load_config
from fitngp.dataset import DatasetWriter, load_dataset
from fitngp.drivers.base import (
    ArmDisconnected,
    ArmFault,
    ArmStatus,
    CameraTimeout,
    Frame,
    Intrinsics,
    ProtectiveStop,
    StaleState,
)
from fitngp.io import atomic_write_json

N_VIEWS = 6
N_STEPS = 20
INTR = Intrinsics(20.0, 20.0, 7.5, 5.5, 16, 12)


class FakeArm:
    """An arm with scheduled faults. A protective stop stays until the test (the operator) clears it."""

    def __init__(self, events: list):
        self.events = events
        self.is_connected = False
        self.q = np.zeros(6)
        self.faults: dict[int, type] = {}  # view index → fault raised while moving there
        self.protective = False
        self.block_view: int | None = None  # execute() to this view waits until stop()
        self._stopped = threading.Event()
        self.reads = 0
        self.moves: list[int] = []

    def connect(self):
        self.events.append("arm.connect")
        self.is_connected = True

    def close(self):
        self.is_connected = False

    def status(self):
        if self.protective:
            return ArmStatus.PROTECTIVE_STOP
        return ArmStatus.OK if self.is_connected else ArmStatus.DISCONNECTED

    def joint_positions(self):
        self.reads += 1
        if not self.is_connected:
            raise ArmDisconnected("not connected")
        return self.q.copy()

    def move_to(self, view: int):
        if not self.is_connected:
            raise ArmDisconnected("not connected")
        if self.protective:
            raise ProtectiveStop("still in a protective stop")
        self._stopped.clear()
        fault = self.faults.pop(view, None)
        if fault is ProtectiveStop:
            self.protective = True
        if fault is ArmDisconnected:
            self.is_connected = False
        if fault is not None:
            raise fault(f"injected at view {view}")
        if self.block_view == view:
            self.block_view = None
            if not self._stopped.wait(5):
                raise AssertionError("nobody stopped the arm")
            raise ArmFault("the move was stopped")
        self.q = np.full(6, 0.1 * view)
        self.moves.append(view)

    def stop(self):
        self.events.append("arm.stop")
        self._stopped.set()


class FakeCamera:
    def __init__(self):
        self.is_connected = False
        self.timeout_at: int | None = None

    def connect(self):
        self.is_connected = True

    def close(self):
        self.is_connected = False

    def intrinsics(self):
        return INTR

    def capture(self, view: int) -> Frame:
        if self.timeout_at == view:
            self.timeout_at = None
            raise CameraTimeout(f"no frame at view {view}")
        img = np.full((12, 16, 3), 10 * view, np.uint8)
        return Frame(img, time.monotonic(), 8000.0)


def fake_scan(ctx: StageContext) -> bool:
    ctx.state["start_q"] = ctx.arm.joint_positions()  # re-read on every (re)start
    w = DatasetWriter(ctx.run.scan_dir, INTR)
    have = w.captured_views()
    for v in range(N_VIEWS):
        if v in have:
            continue
        if ctx.should_stop():
            return False
        ctx.arm.move_to(v)
        frame = ctx.camera.capture(v)
        pose = np.eye(4)
        pose[:3, 3] = [0.1 * v, 0.0, 0.5]
        rel = w.add(frame.image, pose, v)
        ctx.progress(len(w.frames), N_VIEWS, image=str(ctx.run.scan_dir / rel), view_index=v)
    return True


def _wait_for_stop(cell, timeout: float = 10.0) -> None:
    """Block a fake stage until the cell has stopped the arm (a fixed sleep raced under load:
    the stage finished before the main thread ran the Ctrl-C handler)."""
    deadline = time.monotonic() + timeout
    while "arm.stop" not in cell.events and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.05)


def fake_field(ctx: StageContext, hook=None) -> bool:
    ds = load_dataset(ctx.run.scan_dir)
    ck = ctx.run.field_dir / "ckpt.json"
    st = json.loads(ck.read_text()) if ck.is_file() else {"step": 0, "acc": 0.0}
    base = float(np.mean(ds.poses()[:, :3, 3]))
    while st["step"] < N_STEPS:
        if ctx.should_stop():
            atomic_write_json(ck, st)
            return False
        st["acc"] += base * (st["step"] + 1)
        st["step"] += 1
        if hook:
            hook(st["step"])
        atomic_write_json(ck, st)
        ctx.progress(st["step"], N_STEPS, loss=1.0 / st["step"], psnr=10.0 + st["step"])
    return True


def fake_propose(ctx: StageContext) -> bool:
    st = json.loads((ctx.run.field_dir / "ckpt.json").read_text())
    atomic_write_json(ctx.run.proposals_path, {"proposals": [{"centre": [st["acc"], 0, 0]}]})
    return True


def fake_fit(ctx: StageContext) -> bool:
    from fitngp.cell.report import write_report

    p = json.loads(ctx.run.proposals_path.read_text())["proposals"][0]
    T = np.eye(4)
    T[:3, 3] = p["centre"]
    atomic_write_json(ctx.run.poses_path, {"frame": "base", "units": "m", "objects": [
        {"name": "nut_1", "model": "m8_nut", "base_T_obj": T.tolist(), "position_m": T[:3, 3].tolist(),
         "quaternion_xyzw": [0, 0, 0, 1], "fitness": 0.8, "margin": 0.1, "symmetry": "dihedral:6",
         "error": {"translation_mm": 0.1, "rotation_deg": 0.2}}]})
    write_report(ctx.run, ctx.config)
    return True


def fake_pipeline(field_hook=None) -> Pipeline:
    p = Pipeline()
    p.stages.update({Stage.SCAN: fake_scan, Stage.FIELD: lambda c: fake_field(c, field_hook),
                     Stage.PROPOSE: fake_propose, Stage.FIT: fake_fit})
    return p


@pytest.fixture
def make_cell(tmp_path):
    cells = []

    def make(field_hook=None, runs="runs"):
        events: list = []
        arm, cam = FakeArm(events), FakeCamera()
        cell = Cell(load_config(), arm=arm, camera=cam, runs_dir=tmp_path / runs, pipeline=fake_pipeline(field_hook))
        cell.channel.subscribe(lambda m: events.append(m) if isinstance(m, Transition) else None)
        cell.events = events
        cells.append(cell)
        return cell

    yield make
    for c in cells:
        c.close()


def frames_of(run_dir: Path) -> list[tuple[int, list]]:
    ds = load_dataset(run_dir / "scan")
    return [(f.view_index, f.base_T_cam.tolist()) for f in ds.frames]


def poses_of(run_dir: Path) -> list:
    return [o["base_T_obj"] for o in json.loads((run_dir / "poses.json").read_text())["objects"]]


@pytest.fixture
def reference(make_cell):
    cell = make_cell(runs="ref")
    cell.connect()
    assert cell.run_job() is State.DONE
    return cell.run_dir


# ---------------------------------------------------------------------------------------------


def test_full_job_writes_the_run_folder(make_cell):
    cell = make_cell()
    with pytest.raises(TransitionError):
        cell.run_job()  # not connected yet
    cell.connect()
    assert cell.state is State.READY
    assert cell.run_job() is State.DONE
    run = cell.run_dir
    for name in ("config.yaml", "run.json", "log.jsonl", "scan/transforms.json", "poses.json", "report.md"):
        assert (run / name).is_file(), name
    assert len(load_dataset(run / "scan")) == N_VIEWS
    assert cell.results and cell.results[0]["name"] == "nut_1"
    assert cell.last_image is not None and cell.last_image.is_file()
    # the config written reloads to the same config
    assert load_config(RunFolder.open(run).config_path).scan == cell.config.scan
    meta = json.loads((run / "run.json").read_text())
    assert {s: meta["stages"][s]["status"] for s in ("scan", "field", "propose", "fit", "rescan")} == dict.fromkeys(
        ("scan", "field", "propose", "fit", "rescan"), "done")
    log = RunFolder.open(run).read_log()
    after = [r["after"] for r in log if r.get("kind") == "transition"]
    # the rescan stage runs (and, with rescan.rounds 0, does nothing) between the fit and done
    assert after == ["scanning", "reconstructing", "proposing", "fitting", "rescanning", "done"]
    assert any(r.get("kind") == "progress" and r["stage"] == "field" and "psnr" in r["metrics"] for r in log)
    report = (run / "report.md").read_text()
    assert "nut_1" in report and "| fit | done |" in report


@pytest.mark.parametrize("fault", [ProtectiveStop, ArmDisconnected, StaleState, CameraTimeout])
def test_fault_mid_scan_keeps_frames_and_resume_matches(make_cell, reference, fault):
    cell = make_cell()
    k = 3
    if fault is CameraTimeout:
        cell.camera.timeout_at = k
    else:
        cell.arm.faults[k] = fault
    cell.connect()
    assert cell.run_job() is State.FAULT
    f = cell.machine.last_fault
    assert f.kind == fault.__name__ and f.hint == fault.hint
    assert "arm.stop" in cell.events  # the arm was stopped
    # nothing captured is lost: views 0..k-1 are on disk and valid
    assert [v for v, _ in frames_of(cell.run_dir)] == list(range(k))
    meta = json.loads((cell.run_dir / "run.json").read_text())
    assert meta["state"] == "fault" and meta["stages"]["scan"]["status"] == "fault"
    assert meta["fault"]["kind"] == fault.__name__
    if fault is ProtectiveStop:
        # software never clears a protective stop: resume refuses until the operator does
        assert cell.resume() is State.FAULT
        assert cell.arm.protective
        cell.arm.protective = False  # the operator clears it on the pendant
    reads = cell.arm.reads
    assert cell.resume() is State.DONE
    assert cell.arm.reads > reads  # re-read the actual joints before re-planning
    # a failed move is never replayed: the resumed scan moves (re-planned) to the first view not
    # captured; after a camera timeout the arm already stands there, so that view is visited twice
    expected_moves = [*range(k + 1), *range(k, N_VIEWS)] if fault is CameraTimeout else list(range(N_VIEWS))
    assert cell.arm.moves == expected_moves
    assert frames_of(cell.run_dir) == frames_of(reference)
    assert poses_of(cell.run_dir) == poses_of(reference)


def test_stop_during_training_then_resume(make_cell, reference):
    cell_box = {}

    def hook(step):
        if step == 7:
            threading.Thread(target=cell_box["cell"].stop).start()
            _wait_for_stop(cell_box["cell"])

    cell = make_cell(field_hook=hook)
    cell_box["cell"] = cell
    cell.connect()
    assert cell.run_job() is State.STOPPED
    # arm.stop() came before the machine's Stop transition
    i_stop = cell.events.index("arm.stop")
    i_tr = next(i for i, e in enumerate(cell.events) if isinstance(e, Transition) and isinstance(e.event, Stop))
    assert i_stop < i_tr
    ck = json.loads((cell.run_dir / "field" / "ckpt.json").read_text())
    assert 7 <= ck["step"] < N_STEPS
    assert cell.machine.resume_to is State.RECONSTRUCTING
    assert cell.resume() is State.DONE
    assert poses_of(cell.run_dir) == poses_of(reference)


def test_stop_mid_move_from_another_thread(make_cell, reference):
    cell = make_cell()
    cell.arm.block_view = 2
    cell.connect()
    threading.Timer(0.2, cell.stop).start()
    assert cell.run_job() is State.STOPPED
    assert [v for v, _ in frames_of(cell.run_dir)] == [0, 1]
    meta = json.loads((cell.run_dir / "run.json").read_text())
    assert meta["stages"]["scan"]["status"] == "interrupted" and meta["state"] == "stopped"
    assert cell.machine.last_fault is None  # a stop is not a fault
    assert cell.resume() is State.DONE
    assert frames_of(cell.run_dir) == frames_of(reference)


def test_resume_from_the_run_folder_in_a_new_cell(make_cell, reference):
    cell = make_cell()
    cell.arm.faults[4] = ArmDisconnected
    cell.connect()
    assert cell.run_job() is State.FAULT
    run_dir = cell.run_dir
    cell.close()
    fresh = make_cell()  # a new process: `fitngp run --resume RUN`
    fresh.connect()
    assert fresh.run_job(resume_dir=run_dir) is State.DONE
    assert fresh.run_dir == run_dir
    assert fresh.arm.moves == [4, 5]
    assert frames_of(run_dir) == frames_of(reference)
    assert poses_of(run_dir) == poses_of(reference)


def test_pause_between_views_and_resume(make_cell, reference):
    cell = make_cell()
    orig = cell.arm.move_to

    def move(v):
        if v == 2:
            cell.pause()
        orig(v)

    cell.arm.move_to = move
    cell.connect()
    assert cell.run_job() is State.PAUSED
    assert [v for v, _ in frames_of(cell.run_dir)] == [0, 1, 2]
    assert cell.resume() is State.DONE
    assert frames_of(cell.run_dir) == frames_of(reference)


def test_abort_keeps_the_run_folder(make_cell):
    cell = make_cell()
    cell.camera.timeout_at = 1
    cell.connect()
    assert cell.run_job() is State.FAULT
    cell.abort()
    assert cell.state is State.READY
    assert len(load_dataset(cell.run_dir / "scan")) == 1
    with pytest.raises(TransitionError):
        cell.resume()


def test_rerun_a_later_stage_on_saved_data(make_cell, reference):
    cell = make_cell()
    cell.connect()
    assert cell.run_job(Stage.PROPOSE, resume_dir=reference) is State.DONE
    assert cell.arm.moves == []  # nothing moved: the scan and the field were on disk
    assert poses_of(reference) == poses_of(cell.run_dir)


def test_a_stage_that_crashes_faults_with_the_cause(make_cell):
    cell = make_cell()

    def boom(ctx):
        raise ValueError("bad field")

    cell.pipeline.stages[Stage.FIELD] = boom
    cell.connect()
    assert cell.run_job() is State.FAULT
    assert cell.machine.last_fault.kind == "error" and "bad field" in cell.machine.last_fault.cause
    assert any(r.get("kind") == "error" for r in RunFolder.open(cell.run_dir).read_log())
    cell.pipeline.stages[Stage.FIELD] = fake_pipeline().stages[Stage.FIELD]
    assert cell.resume() is State.DONE


def test_connect_fault_then_resume_reconnects(make_cell):
    cell = make_cell()

    def fail():
        raise ArmDisconnected("no route to host")

    cell.arm.connect = fail
    cell.connect()
    assert cell.state is State.FAULT and cell.machine.last_fault.kind == "ArmDisconnected"
    del cell.arm.connect
    assert cell.resume() is State.READY


def test_stop_publishes_and_every_event_reaches_the_channel(make_cell):
    cell = make_cell()
    seen = []
    cell.channel.subscribe(seen.append)
    cell.connect()
    cell.stop()
    assert cell.state is State.STOPPED
    assert [m.after for m in seen if isinstance(m, Transition)] == [State.CONNECTING, State.READY, State.STOPPED]
    assert not any(isinstance(m, Transition) and isinstance(m.event, Fault) for m in seen)


def test_core_never_imports_textual():
    code = ("import sys, fitngp.cell.cell, fitngp.cell.headless, fitngp.cell.calibrate, fitngp.cell.pipeline; "
            "bad = [m for m in sys.modules if m.split('.')[0] == 'textual' or m.startswith('fitngp.tui')]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_headless_prints_results_and_ctrl_c_leaves_a_resumable_run(make_cell, reference):
    import io
    import os
    import signal

    from rich.console import Console

    from fitngp.cell.headless import run_headless

    out = io.StringIO()
    cell = make_cell()
    assert run_headless(cell, console=Console(file=out, width=120)) == 0
    text = out.getvalue()
    assert "nut_1" in text and "worst error vs ground truth" in text

    # Ctrl-C during training: SIGINT reaches the main thread, which stops the arm
    def hook(step):
        if step == 5:
            os.kill(os.getpid(), signal.SIGINT)
            _wait_for_stop(cell)

    out = io.StringIO()
    cell = make_cell(field_hook=hook)
    # what a real process has: Python's default handler (Ctrl-C raises KeyboardInterrupt in the
    # main thread); in a fresh clone's full suite something earlier left another one installed
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        code = run_headless(cell, console=Console(file=out, width=120))
    finally:
        signal.signal(signal.SIGINT, old)
    assert code == 130
    assert cell.state is State.STOPPED and "arm.stop" in cell.events
    assert "--resume" in out.getvalue()
    run_dir = cell.run_dir
    fresh = make_cell()
    assert run_headless(fresh, resume_dir=run_dir, console=Console(file=io.StringIO())) == 0
    assert poses_of(run_dir) == poses_of(reference)


def test_calibration_is_a_job_of_its_own(make_cell):
    cell = make_cell()
    with pytest.raises(TransitionError):
        cell.run_calibration()
    cell.connect()
    seen = []
    cell.pipeline.stages[Stage.CALIBRATE] = lambda ctx: seen.append(ctx.run.root) or True
    assert cell.run_calibration() is State.READY
    assert seen and seen[0].is_dir()
    assert cell.run_job() is State.DONE  # a scan job afterwards gets its own run folder
    assert cell.run_dir != seen[0]


def test_abort_mid_move_stops_the_arm_and_ends_the_job(make_cell):
    cell = make_cell()
    cell.arm.block_view = 3
    cell.connect()

    def abort_once_blocked() -> None:  # mid-move at view 3, however slow the machine is
        t0 = time.monotonic()
        while cell.arm.block_view is not None and time.monotonic() - t0 < 30:
            time.sleep(0.005)
        time.sleep(0.05)
        cell.abort()

    threading.Thread(target=abort_once_blocked).start()
    assert cell.run_job() is State.READY
    assert "arm.stop" in cell.events
    assert [v for v, _ in frames_of(cell.run_dir)] == [0, 1, 2]
    with pytest.raises(TransitionError):
        cell.resume()
