"""A small stand-in Cell with the real Cell's API, driving a real CellMachine and Channel.

Used by the TUI tests for crafted, deterministic screens (snapshots) and for behaviour that must
not depend on the pipeline's speed. The arm moves in a control loop of ``period`` seconds and
checks its stop flag every period, like the simulated arm.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
from PIL import Image

from fitngp.cell.machine import (
    STAGE_STATE,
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
    TransitionError,
)
from fitngp.cell.progress import Channel
from fitngp.drivers.base import ArmFault, ArmStatus, ProtectiveStop


class FakeArm:
    def __init__(self, period: float = 0.002):
        self.period = period
        self.is_connected = False
        self.q = np.zeros(6)
        self.moving = False
        self.fault: ArmStatus | None = None
        self.steps = 0
        self.stop_time: float | None = None
        self.last_step_time: float | None = None
        self._stop = threading.Event()

    def connect(self) -> None:
        self.is_connected = True

    def close(self) -> None:
        self.stop()
        self.is_connected = False

    def execute(self, n_steps: int) -> None:
        self._stop.clear()
        self.moving = True
        try:
            for _ in range(n_steps):
                if self._stop.is_set():
                    raise ArmFault("stopped by the operator")
                self.q = self.q + 1e-3
                self.steps += 1
                self.last_step_time = time.monotonic()
                time.sleep(self.period)
        finally:
            self.moving = False

    def stop(self) -> None:
        self._stop.set()
        self.stop_time = time.monotonic()

    def status(self) -> ArmStatus:
        if not self.is_connected:
            return ArmStatus.DISCONNECTED
        if self.fault is not None:
            return self.fault
        return ArmStatus.MOVING if self.moving else ArmStatus.OK


class FakeDevice:
    def __init__(self) -> None:
        self.is_connected = False

    def connect(self) -> None:
        self.is_connected = True

    def close(self) -> None:
        self.is_connected = False


def write_png(path: Path, seed: int, size: tuple[int, int] = (64, 48)) -> Path:
    w, h = size
    y, x = np.mgrid[0:h, 0:w]
    rgb = np.stack([(x * 4 + seed * 40) % 256, (y * 5) % 256, (x + y + seed * 17) % 256], -1).astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb).save(path)
    return path


class FakeCell:
    """Scan → field → propose → fit in a few hundred milliseconds, with the real Cell's API."""

    def __init__(self, config, runs_dir: Path, views: int = 6, field_steps: int = 4,
                 objects: tuple[str, ...] = ("nut_1", "washer_1"), move_steps: int = 10,
                 fault_at_view: int = -1, period: float = 0.002):
        self.config = config
        self.machine = CellMachine()
        self.channel = Channel()
        self.machine.subscribe(self.channel.publish)
        self.arm = FakeArm(period)
        self.camera = FakeDevice()
        self.gripper = FakeDevice()
        self.runs_dir = Path(runs_dir)
        self.run_dir: Path | None = None
        self.results: list[dict] = []
        self.last_image: Path | None = None
        self.views, self.field_steps, self.objects = views, field_steps, objects
        self.move_steps, self.fault_at_view = move_steps, fault_at_view
        self.next_view = 0
        self.closed = False

    # blocking -------------------------------------------------------------------------------
    def connect(self) -> State:
        self.machine.handle(Connect())
        for d in (self.arm, self.camera, self.gripper):
            d.connect()
        return self.machine.handle(StageFinished(Stage.CONNECT))

    def run_job(self, stage: Stage = Stage.SCAN, resume_dir=None) -> State:
        self.machine.handle(Start(stage))
        self.run_dir = self.runs_dir / "run-0001"
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.results, self.next_view = [], 0
        self.channel.log(f"run folder {self.run_dir}")
        return self._run_from(stage)

    def resume(self) -> State:
        self.arm.fault = None
        state = self.machine.handle(Resume())
        return self._run_from(next(s for s, st in STAGE_STATE.items() if st is state))

    def run_calibration(self) -> State:
        self.machine.handle(Start(Stage.CALIBRATE))
        return self.machine.handle(StageFinished(Stage.CALIBRATE))

    # immediate ------------------------------------------------------------------------------
    def stop(self) -> None:
        self.arm.stop()
        self.machine.handle(Stop())

    def pause(self) -> None:
        self.machine.handle(Pause())

    def abort(self) -> None:
        self.machine.handle(Abort())

    def close(self) -> None:
        self.closed = True
        for d in (self.arm, self.camera, self.gripper):
            d.close()

    # the job --------------------------------------------------------------------------------
    def _run_from(self, stage: Stage) -> State:
        order = [Stage.SCAN, Stage.FIELD, Stage.PROPOSE, Stage.FIT]
        for s in order[order.index(stage):]:
            if not getattr(self, f"_{s.value}")():
                return self.machine.state
            try:
                self.machine.handle(StageFinished(s))
            except TransitionError:
                return self.machine.state
        return self.machine.state

    def _running(self, stage: Stage) -> bool:
        return self.machine.state is STAGE_STATE[stage]

    def _scan(self) -> bool:
        while self.next_view < self.views:
            if not self._running(Stage.SCAN):
                return False
            i = self.next_view
            if i == self.fault_at_view:
                self.fault_at_view = -1
                self.arm.fault = ArmStatus.PROTECTIVE_STOP
                self.channel.log(f"protective stop while moving to view {i}", "error")
                self.machine.handle(Fault(f"protective stop while moving to view {i}", ProtectiveStop.hint,
                                          "protective_stop"))
                return False
            try:
                self.arm.execute(self.move_steps)
            except ArmFault:
                return False
            path = write_png(self.run_dir / "scan" / "images" / f"frame_{i:04d}.png", i)
            self.last_image = path
            self.next_view += 1
            self.channel.progress("scan", i + 1, self.views, image=str(path), view_index=i)
        return True

    def _field(self) -> bool:
        for k in range(self.field_steps):
            if not self._running(Stage.FIELD):
                return False
            time.sleep(0.005)
            self.channel.progress("field", k + 1, self.field_steps, loss=0.1 / (k + 1), psnr=20.0 + k)
        return True

    def _propose(self) -> bool:
        self.channel.progress("propose", 1, 1, message=f"{len(self.objects)} clusters")
        return self._running(Stage.PROPOSE)

    def _fit(self) -> bool:
        for j, name in enumerate(self.objects):
            if not self._running(Stage.FIT):
                return False
            write_png(self.run_dir / "overlays" / f"{name}.png", 10 + j)
            self.results.append(fake_result(name, j))
            self.channel.progress("fit", j + 1, len(self.objects), object=name)
        (self.run_dir / "poses.json").write_text(json.dumps({"frame": "base", "units": "m",
                                                              "objects": self.results}))
        return True


def fake_result(name: str, j: int) -> dict:
    return {"name": name, "model": name.rsplit("_", 1)[0],
            "base_T_obj": [[1, 0, 0, 0.4 + 0.05 * j], [0, 1, 0, -0.02 * j], [0, 0, 1, 0.004], [0, 0, 0, 1]],
            "position_m": [0.4 + 0.05 * j, -0.02 * j, 0.004], "quaternion_xyzw": [0, 0, 0.258819, 0.965926],
            "fitness": 0.83 - 0.1 * j, "margin": 0.12 - 0.11 * j, "symmetry": "hex_nut",
            "error": {"translation_mm": 0.4 + j, "rotation_deg": 0.9 + j}}


def test_fake_cell_runs_a_job(tmp_path):
    from fitngp.config import Config

    cell = FakeCell(Config(), tmp_path)
    assert cell.connect() is State.READY
    assert cell.run_job() is State.DONE
    assert len(cell.results) == 2 and (cell.run_dir / "poses.json").exists()
