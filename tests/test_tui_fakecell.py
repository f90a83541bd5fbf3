"""The real :class:`fitngp.cell.cell.Cell` on small fake drivers and fake stages, for the TUI tests.

The Cell's own machinery (threading, fault policy, stop / pause / abort / resume, run folders) is
real; only the arm, camera and the stage functions are stand-ins, so a whole job takes a few
hundred milliseconds and the screens can be driven deterministically. The arm moves in a control
loop of ``period`` seconds and checks its stop flag every period, like the simulated arm.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
from PIL import Image

from fitngp.cell.cell import Cell
from fitngp.cell.machine import Stage, State
from fitngp.cell.pipeline import Pipeline, StageContext
from fitngp.config import Config
from fitngp.drivers.base import ArmFault, ArmStatus, ProtectiveStop


class FakeArm:
    """Moves ``move_steps`` control periods per view; a scheduled protective stop stays until cleared."""

    def __init__(self, period: float = 0.002, move_steps: int = 10):
        self.period = period
        self.move_steps = move_steps
        self.is_connected = False
        self.q = np.zeros(6)
        self.moving = False
        self.protective = False
        self.protective_at_view: int | None = None
        self.steps = 0
        self.stop_time: float | None = None
        self.last_step_time: float | None = None
        self._stop = threading.Event()

    def connect(self) -> None:
        self.is_connected = True

    def close(self) -> None:
        self.stop()
        self.is_connected = False

    def joint_positions(self) -> np.ndarray:
        return self.q.copy()

    def move_to_view(self, view: int) -> None:
        self._stop.clear()
        if view == self.protective_at_view:
            self.protective_at_view = None
            self.protective = True
            raise ProtectiveStop(f"protective stop while moving to view {view}")
        self.moving = True
        try:
            for _ in range(self.move_steps):
                if self._stop.is_set():
                    raise ArmFault("the move was stopped")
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
        if self.protective:
            return ArmStatus.PROTECTIVE_STOP
        return ArmStatus.MOVING if self.moving else ArmStatus.OK


class FakeDevice:
    def __init__(self) -> None:
        self.is_connected = False

    def connect(self) -> None:
        self.is_connected = True

    def close(self) -> None:
        self.is_connected = False

    def activate(self) -> None:
        pass


def write_png(path: Path, seed: int, size: tuple[int, int] = (64, 48)) -> Path:
    w, h = size
    y, x = np.mgrid[0:h, 0:w]
    rgb = np.stack([(x * 4 + seed * 40) % 256, (y * 5) % 256, (x + y + seed * 17) % 256], -1).astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb).save(path)
    return path


def fake_result(name: str, j: int) -> dict:
    return {"name": name, "model": name.rsplit("_", 1)[0],
            "base_T_obj": [[1, 0, 0, 0.4 + 0.05 * j], [0, 1, 0, -0.02 * j], [0, 0, 1, 0.004], [0, 0, 0, 1]],
            "position_m": [0.4 + 0.05 * j, -0.02 * j, 0.004], "quaternion_xyzw": [0, 0, 0.258819, 0.965926],
            "fitness": 0.83 - 0.1 * j, "margin": 0.12 - 0.11 * j, "symmetry": "hex_nut",
            "error": {"translation_mm": 0.4 + j, "rotation_deg": 0.9 + j}}


def fake_pipeline(views: int = 6, field_steps: int = 4, objects: tuple[str, ...] = ("nut_1", "washer_1")) -> Pipeline:
    def scan(ctx: StageContext) -> bool:
        images = ctx.run.scan_dir / "images"
        done = len(list(images.glob("*.png"))) if images.is_dir() else 0  # resume skips what is on disk
        for i in range(done, views):
            if ctx.should_stop():
                return False
            ctx.arm.move_to_view(i)
            path = write_png(images / f"frame_{i:04d}.png", i)
            ctx.progress(i + 1, views, image=str(path), view_index=i)
        return True

    def field(ctx: StageContext) -> bool:
        for k in range(field_steps):
            if ctx.should_stop():
                return False
            time.sleep(0.005)
            ctx.progress(k + 1, field_steps, loss=0.1 / (k + 1), psnr=20.0 + k)
        return True

    def propose(ctx: StageContext) -> bool:
        ctx.progress(1, 1, f"{len(objects)} clusters")
        return True

    def fit(ctx: StageContext) -> bool:
        results = []
        for j, name in enumerate(objects):
            write_png(ctx.run.overlays_dir / f"{name}.png", 10 + j)
            results.append(fake_result(name, j))
            ctx.progress(j + 1, len(objects), object=name)
        ctx.run.poses_path.write_text(json.dumps({"frame": "base", "units": "m", "objects": results}))
        return True

    p = Pipeline()
    p.stages.update({Stage.SCAN: scan, Stage.FIELD: field, Stage.PROPOSE: propose, Stage.FIT: fit})
    return p


def fake_cell(runs_dir: Path, config: Config | None = None, *, period: float = 0.002, move_steps: int = 10,
              **pipeline_kw) -> Cell:
    """A real Cell on fake drivers and fake stages."""
    config = config or Config()
    return Cell(config, arm=FakeArm(period, move_steps), camera=FakeDevice(), gripper=FakeDevice(),
                runs_dir=Path(runs_dir), pipeline=fake_pipeline(**pipeline_kw))


def test_fake_cell_runs_a_job(tmp_path):
    cell = fake_cell(tmp_path)
    cell.connect()
    assert cell.state is State.READY
    assert cell.run_job() is State.DONE
    assert len(cell.results) == 2 and (cell.run_dir / "poses.json").exists()


def table_rows(app) -> int:
    """Rows of the screen's DataTable; -1 until the screen has mounted one.

    The results screen becomes ``app.screen`` when it is pushed and fills its table in
    ``on_mount``, a moment later: a slow machine can see the screen with an empty table.
    """
    from textual.css.query import NoMatches

    try:
        return app.screen.query_one("DataTable").row_count
    except NoMatches:
        return -1
