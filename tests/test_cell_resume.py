"""A resume on the cell: the run folder is held by one job at a time, and what a killed job left
half-written is removed (issue #25). The cell's machinery with the in-test fakes of
test_cell_pipeline (6 views, 20 "training" steps)."""

from __future__ import annotations

import json
import os

import pytest
from test_cell_pipeline import FakeArm, FakeCamera, fake_pipeline

from fitngp.cell.cell import Cell
from fitngp.cell.machine import State
from fitngp.cell.progress import LogLine
from fitngp.cell.runs import LOCK_FILE
from fitngp.config import load_config
from fitngp.errors import InputError


@pytest.fixture
def make_cell(tmp_path):
    cells: list[Cell] = []

    def make(runs: str = "runs") -> Cell:
        cell = Cell(load_config(), arm=FakeArm([]), camera=FakeCamera(), runs_dir=tmp_path / runs,
                    pipeline=fake_pipeline())
        cells.append(cell)
        return cell

    yield make
    for c in cells:
        c.close()


def test_the_cell_holds_its_run_for_the_job_and_frees_it_on_close(make_cell):
    cell = make_cell()
    cell.connect()
    assert cell.run_job() is State.DONE
    lock = json.loads((cell.run_dir / LOCK_FILE).read_text())
    assert lock["pid"] == os.getpid()  # held while the run is the cell's (resume() may continue it)
    other = make_cell(runs="other")
    other.connect()
    cell.close()
    assert not (cell.run_dir / LOCK_FILE).exists()
    assert other.run_job(resume_dir=cell.run_dir) is State.DONE  # free again: the other cell may take it


def test_a_second_cell_may_not_resume_a_run_another_holds(make_cell, monkeypatch):
    import fitngp.cell.runs as runs

    cell = make_cell()
    cell.connect()
    assert cell.run_job() is State.DONE
    # another process holds it: its pid is alive, and not ours
    (cell.run_dir / LOCK_FILE).write_text(json.dumps({"pid": os.getppid(), "host": runs.socket.gethostname()}))
    other = make_cell(runs="other")
    other.connect()
    with pytest.raises(InputError, match=f"this run is held by another job \\(pid {os.getppid()}"):
        other.run_job(resume_dir=cell.run_dir)
    assert other.state is State.READY  # nothing started


def test_a_resume_removes_the_half_written_files_a_killed_job_left(make_cell):
    cell = make_cell()
    cell.connect()
    assert cell.run_job() is State.DONE
    run = cell.run_dir
    cell.close()
    orphans = [run / ".run.json.k3j2.tmp", run / "scan" / ".transforms.json.x8a.tmp",
               run / "scan" / "images" / ".frame_0003.png.q1.tmp"]
    for p in orphans:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"half")
    again = make_cell(runs="again")
    lines: list[str] = []
    again.channel.subscribe(lambda m: lines.append(m.message) if isinstance(m, LogLine) else None)
    again.connect()
    assert again.run_job(resume_dir=run) is State.DONE
    assert not any(p.exists() for p in orphans) and not list(run.rglob("*.tmp"))
    assert any("removed 3 half-written file(s) an interrupted job left" in x for x in lines), lines
