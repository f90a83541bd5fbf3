"""The fault suite (issue #25): every injected fault and every way of ending a job, in every
stage, then a resume — and the resumed job must end where a clean run ends.

For each case: the arm halted (the fault policy's or the stop's ``arm.stop()`` came first, and the
arm did not move after it), the exit code and the message, nothing lost (every frame captured
before the interruption is on disk and in transforms.json, no ``.tmp`` left after the resume), and
the resumed job's camera poses and fitted object poses equal the clean run's within 0.1 mm / 0.1°.

- the arm's and the camera's faults (protective stop, disconnect, stall, camera timeout) and the
  field's and the fit's (a checkpoint write error, the compute device lost in the field or in the
  fit), in this process through ``fitngp.cli.main`` (``sim.faults``), each at the first, a middle
  and the last point (the view the scan visits, the training step, the fraction of the fit):
  4 × 3 + 3 × 3 cases;
- SIGINT, SIGTERM and kill -9 in each stage (scan, field, local fields, fit), and a second Ctrl-C
  that forces the exit: ``fitngp run --headless --sim`` in a subprocess, resumed with
  ``fitngp run --headless --resume RUN`` (in this process: one process start less per case).

One clean reference run per config (a module fixture): the step-budget cell of
``tests/data/fault_tiny.yaml`` (6 views at 48×36, a 40-step field, an 8-hypothesis fit: ~20 s a
job), and ``fault_tiny_local.yaml`` (a finer grid that yields one local field: ~45 s) for the
local-fields stage only.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from fitngp.cli import main

pytestmark = pytest.mark.slow

TINY = Path(__file__).resolve().parent / "data" / "fault_tiny.yaml"
TINY_LOCAL = Path(__file__).resolve().parent / "data" / "fault_tiny_local.yaml"
STAGES = ("scan", "field", "propose", "fit")


# --- helpers ------------------------------------------------------------------------------------


def the_run(out: Path) -> Path:
    (run,) = [p for p in out.iterdir() if p.is_dir()]
    return run


def meta(run: Path) -> dict:
    return json.loads((run / "run.json").read_text())


def frames(run: Path) -> dict[int, np.ndarray]:
    """view_index → base_T_cam (OpenCV axes) of every frame in scan/transforms.json, each of
    whose images must be on disk."""
    if not (run / "scan" / "transforms.json").is_file():
        return {}  # nothing captured yet
    doc = json.loads((run / "scan" / "transforms.json").read_text())
    out = {}
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    for f in doc["frames"]:
        assert (run / "scan" / f["file_path"]).is_file(), f["file_path"]
        out[int(f["fitngp"]["view_index"])] = np.asarray(f["transform_matrix"], float) @ flip
    return out


def images_on_disk(run: Path) -> set[str]:
    return {str(p.relative_to(run / "scan")) for p in (run / "scan" / "images").glob("*.png")}


def objects(run: Path) -> dict[str, np.ndarray]:
    doc = json.loads((run / "poses.json").read_text())
    return {o["name"]: np.asarray(o["base_T_obj"], float) for o in doc["objects"]}


def pose_gap(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(mm, deg) between two poses."""
    d = np.linalg.inv(a) @ b
    ang = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3]) * 1000), float(ang)


def assert_same_poses(got: dict, want: dict, what: str) -> None:
    assert sorted(got) == sorted(want), f"{what}: {sorted(got)} vs {sorted(want)}"
    for k in want:
        mm, deg = pose_gap(got[k], want[k])
        assert mm <= 0.1 and deg <= 0.1, f"{what} {k}: {mm:.4f} mm, {deg:.4f}° from the clean run"


def assert_resumed_like_clean(run: Path, clean: Path) -> None:
    m = meta(run)
    assert m["state"] == "done" and all(m["stages"][s]["status"] == "done" for s in STAGES), m
    assert not list(run.rglob("*.tmp")), list(run.rglob("*.tmp"))  # nothing half-written is left
    assert not (run / ".fitngp.lock").exists()
    assert images_on_disk(run) == images_on_disk(clean)
    assert_same_poses(frames(run), frames(clean), "camera")
    refined = {i: np.asarray(f["transform_matrix"]) for i, f in
               enumerate(json.loads((run / "field" / "transforms_refined.json").read_text())["frames"])}
    refined_clean = {i: np.asarray(f["transform_matrix"]) for i, f in
                     enumerate(json.loads((clean / "field" / "transforms_refined.json").read_text())["frames"])}
    assert_same_poses(refined, refined_clean, "refined camera")
    assert_same_poses(objects(run), objects(clean), "object")


def config_with(tmp: Path, **faults) -> Path:
    p = tmp / "cell.yaml"
    p.write_text(yaml.safe_dump({"extends": str(TINY), "sim": {"faults": faults}}))
    return p


def reference_run(tmp_path_factory, name: str, config: Path) -> Path:
    """An uninterrupted headless run of ``config``: what a faulted-then-resumed run must match."""
    out = tmp_path_factory.mktemp(name)
    assert main(["run", "--headless", "--sim", "--config", str(config), "--out", str(out)]) == 0
    return the_run(out)


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    run = reference_run(tmp_path_factory, "clean", TINY)
    assert objects(run), "the reference run must fit something for the poses to be compared"
    return run


@pytest.fixture(scope="module")
def clean_local(tmp_path_factory) -> Path:
    run = reference_run(tmp_path_factory, "clean_local", TINY_LOCAL)
    assert json.loads((run / "field" / "report.json").read_text())["local_fields"], "no local field to stop"
    return run


@pytest.fixture(scope="module")
def scan_views() -> list[int]:
    """The view indices in the order the scan visits them."""
    from fitngp.cell.scan import plan_scan
    from fitngp.config import load_config

    cfg = load_config(TINY)
    return [m.view_index for m in plan_scan(cfg, np.asarray(cfg.arm.home, float)).moves]


class ArmWatch:
    """Records every arm.stop() of the simulated arm: who called it and where the arm was."""

    def __init__(self, monkeypatch):
        from fitngp.sim.arm import SimArm

        self.calls: list[tuple[str, np.ndarray]] = []
        self.arms: list = []
        original = SimArm.stop
        watch = self

        def stop(arm):
            watch.calls.append((sys._getframe(1).f_code.co_name, arm.world.q.copy()))
            if arm not in watch.arms:
                watch.arms.append(arm)
            original(arm)

        monkeypatch.setattr(SimArm, "stop", stop)

    def assert_halted_by(self, caller: str) -> None:
        callers = [c for c, _ in self.calls]
        assert caller in callers, callers
        q_at_stop = self.calls[callers.index(caller)][1]
        for arm in self.arms:  # nothing moved after the stop
            assert np.array_equal(arm.world.q, q_at_stop)


# --- the arm's and the camera's faults ------------------------------------------------------------

ARM_FAULTS = {"protective_stop": "ProtectiveStop", "disconnect": "ArmDisconnected", "stall": "StaleState",
              "camera_timeout": "CameraTimeout"}


POINTS = ("first", "middle", "last")


@pytest.mark.parametrize("fault, point", list(itertools.product(("protective_stop", "disconnect", "stall",
                                                                  "camera_timeout"), POINTS)))
def test_an_arm_or_camera_fault_then_resume(tmp_path, capsys, monkeypatch, clean, scan_views, fault, point):
    k = {"first": 0, "middle": len(scan_views) // 2, "last": len(scan_views) - 1}[point]
    view = scan_views[k]
    watch = ArmWatch(monkeypatch)
    out = tmp_path / "runs"
    assert main(["run", "--headless", "--sim", "--config", str(config_with(tmp_path, **{f"{fault}_at_view": view})),
                 "--out", str(out)]) == 1
    text = capsys.readouterr().out
    run = the_run(out)
    kind = ARM_FAULTS[fault]
    assert f"FAULT (run folder {run}): {kind}" in text and f"resume with: fitngp run --headless --resume {run}" in text
    watch.assert_halted_by("_on_fault")
    m = meta(run)
    assert m["state"] == "fault" and m["fault"]["kind"] == kind and m["stages"]["scan"]["status"] == "fault"
    # nothing lost: the views before the faulted one are on disk and in transforms.json
    have = frames(run)
    assert sorted(have) == sorted(scan_views[:k])
    assert images_on_disk(run) == {f"images/frame_{v:04d}.png" for v in scan_views[:k]}
    assert main(["run", "--headless", "--sim", "--resume", str(run)]) == 0
    assert_resumed_like_clean(run, clean)


# --- the field's and the fit's faults --------------------------------------------------------------

FIELD_FAULTS = {"checkpoint_error_at_step": ("field", "OSError", "no space left on device"),
                "device_lost_at_step": ("field", "ComputeDeviceLost", "compute device was lost"),
                "fit_device_lost_at": ("fit", "ComputeDeviceLost", "compute device was lost")}


@pytest.mark.parametrize("fault, point", list(itertools.product(("checkpoint_error_at_step", "device_lost_at_step",
                                                                  "fit_device_lost_at"), POINTS)))
def test_a_field_or_fit_fault_then_resume(tmp_path, capsys, monkeypatch, clean, fault, point):
    from fitngp.config import load_config

    steps = load_config(TINY).field.max_steps
    at = {"first": 0, "middle": steps // 2, "last": steps}[point] if fault != "fit_device_lost_at" else \
        {"first": 0.0, "middle": 0.5, "last": 1.0}[point]
    stage, kind, words = FIELD_FAULTS[fault]
    watch = ArmWatch(monkeypatch)
    out = tmp_path / "runs"
    assert main(["run", "--headless", "--sim", "--config", str(config_with(tmp_path, **{fault: at})),
                 "--out", str(out)]) == 1
    text = capsys.readouterr().out
    run = the_run(out)
    assert f"FAULT (run folder {run}): error: {stage} failed: {kind}" in text and words in text
    assert "resume with: fitngp run --headless --resume" in text
    watch.assert_halted_by("_on_error")
    m = meta(run)
    assert m["state"] == "fault" and m["stages"][stage]["status"] == "fault"
    assert m["stages"]["scan"]["status"] == "done" and frames(run).keys() == frames(clean).keys()
    assert main(["run", "--headless", "--sim", "--resume", str(run)]) == 0
    assert_resumed_like_clean(run, clean)


# --- SIGINT, SIGTERM, kill -9 in each stage ---------------------------------------------------------

MARKERS = {"scan": "moving to view", "field": "training the field on", "local": "training the local field",
           "fit": "cell: proposing → fitting"}
"""A line the job prints as the stage starts: the signal comes right after it."""


def start_job(args: list[str], env: dict) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "fitngp.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env, bufsize=1)


def wait_for(proc: subprocess.Popen, marker: str, lines: list[str], timeout: float = 300.0) -> None:
    t0 = time.monotonic()
    assert proc.stdout is not None
    for line in proc.stdout:
        lines.append(line)
        if marker in line:
            return
        assert time.monotonic() - t0 < timeout, f"no {marker!r} in {timeout} s"
    raise AssertionError(f"the job ended before {marker!r}:\n{''.join(lines)}")


def finish(proc: subprocess.Popen, lines: list[str]) -> int:
    assert proc.stdout is not None
    rest = threading.Thread(target=lambda: lines.extend(proc.stdout or []))
    rest.start()
    code = proc.wait(timeout=300)
    rest.join()
    return code


@pytest.fixture(scope="module")
def env(tmp_path_factory) -> dict:
    e = dict(os.environ)
    e["PYTHONUNBUFFERED"] = "1"
    return e


SIGNALS = {"SIGINT": (signal.SIGINT, 130, "Ctrl-C: stopping the arm"),
           "SIGTERM": (signal.SIGTERM, 143, "SIGTERM: stopping the arm"),
           "kill -9": (signal.SIGKILL, -9, None)}


@pytest.mark.parametrize("stage", list(MARKERS))
@pytest.mark.parametrize("how", list(SIGNALS))
def test_a_signal_in_a_stage_then_resume(tmp_path, request, capsys, env, how, stage):
    sig, code, words = SIGNALS[how]
    config, clean = (TINY_LOCAL, request.getfixturevalue("clean_local")) if stage == "local" else \
        (TINY, request.getfixturevalue("clean"))
    out = tmp_path / "runs"
    lines: list[str] = []
    proc = start_job(["run", "--headless", "--sim", "--config", str(config), "--out", str(out)], env)
    wait_for(proc, MARKERS[stage], lines)
    proc.send_signal(sig)
    assert finish(proc, lines) == code, "".join(lines)
    text = "".join(lines)
    run = the_run(out)
    m = meta(run)
    if words is not None:
        assert words in text and f"resume with: fitngp run --headless --resume {run}" in text, text
        assert "Traceback" not in text
        assert m["state"] == "stopped" and m["resume_to"], m
        log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines() if x.strip()]
        assert any(r.get("kind") == "transition" and r["event"] == "Stop" for r in log)  # the cell's stop
        unfinished = [s for s in STAGES if m["stages"].get(s, {}).get("status") != "done"]
        assert unfinished and unfinished[0] == {"local": "field"}.get(stage, stage), m
        assert not (run / ".fitngp.lock").exists() and not (out / ".fitngp.lock").exists()
    if (run / "scan" / "transforms.json").is_file():  # every frame on disk is in transforms.json
        assert {f"images/frame_{v:04d}.png" for v in frames(run)} == images_on_disk(run)
    capsys.readouterr()
    assert main(["run", "--headless", "--sim", "--resume", str(run)]) == 0  # here: a process start saved
    if sig == signal.SIGKILL:  # the dead job's locks are taken over, and said so
        err = capsys.readouterr().err
        assert "took over" in err and "which is gone" in err, err
    assert_resumed_like_clean(run, clean)


def test_a_second_ctrl_c_forces_the_exit_and_the_run_stays_resumable(tmp_path, clean, env):
    out = tmp_path / "runs"
    lines: list[str] = []
    proc = start_job(["run", "--headless", "--sim", "--config", str(TINY), "--out", str(out)], env)
    wait_for(proc, MARKERS["field"], lines)
    proc.send_signal(signal.SIGINT)
    wait_for(proc, "Ctrl-C: stopping the arm", lines)
    proc.send_signal(signal.SIGINT)
    assert finish(proc, lines) == 130
    text = "".join(lines)
    run = the_run(out)
    assert "second interrupt: exiting now" in text and f"--resume {run}" in text and "Traceback" not in text
    assert meta(run)["state"] == "stopped"
    assert not (run / ".fitngp.lock").exists() and not (out / ".fitngp.lock").exists()
    assert main(["run", "--headless", "--sim", "--resume", str(run)]) == 0
    assert_resumed_like_clean(run, clean)
