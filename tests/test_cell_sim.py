"""The cell on the simulated cell (SimArm + SimCamera + the real scan): injected faults end in
the right state with nothing captured lost, and resume ends with the dataset an uninterrupted
scan writes. One tiny end-to-end run goes through `fitngp run --headless --sim` with the real
field, proposals and fit; one stops the real field training and resumes it.

Sizes are tiny (8 views at 64×48, a few training steps on a coarse grid) so the module stays
well under a minute on two shared cores; accuracy is tested by the field's and the fit's own
tests and by the full `fitngp run --headless --sim` (see docs/cell.md).
"""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest

from fitngp.cell.cell import Cell
from fitngp.cell.machine import Stage, State
from fitngp.cell.pipeline import Pipeline
from fitngp.cell.progress import Progress
from fitngp.config import load_config, with_overrides
from fitngp.dataset import load_dataset
from fitngp.drivers.base import ArmStatus

TINY = {
    "camera": {"width": 64, "height": 48},
    "scan": {"views": 8, "min_views": 4, "seed": 1},
    # 8 steps: the plumbing, not a field worth fitting, so the quality gates are off here
    # (test_a_starved_field_fails_its_gate_and_exits_1 turns them on)
    "field": {"max_steps": 8, "local_fields": False, "batch_rays": 256, "budget_s": 120,
              "voxel_schedule": [0.008], "schedule_at": [0.0], "eval_every_s": 100, "warmup_steps": 4,
              "gate_min_psnr_db": 0, "gate_min_step_fraction": 0, "gate_max_occupied": 1},
    "fit": {"hypotheses": 8, "iterations": 10, "surface_points": 128, "gate_min_objects": 0},
}
K_FAULT = 3  # the fault comes at the 4th view the scan visits


def view_at_move(k: int) -> int:
    """The view index (transforms.json's view_index, what sim.faults.*_at_view names) of the scan's
    k-th move on the tiny cell."""
    from fitngp.cell.scan import plan_scan

    cfg = tiny_config()
    return plan_scan(cfg, np.asarray(cfg.arm.home, float)).moves[k].view_index


def tiny_config(**faults):
    cfg = with_overrides(load_config(), **TINY)
    if faults:
        cfg = with_overrides(cfg, sim={"faults": faults})
    return cfg


def scan_only_pipeline() -> Pipeline:
    """The real connect and scan stages; the later stages are the cheap fakes of test_cell_pipeline."""
    from test_cell_pipeline import fake_field, fake_fit, fake_propose

    p = Pipeline()
    p.stages.update({Stage.FIELD: fake_field, Stage.PROPOSE: fake_propose, Stage.FIT: fake_fit})
    return p


def sim_cell(tmp_path: Path, name: str, pipeline: Pipeline | None = None, **faults) -> Cell:
    return Cell.from_config(tiny_config(**faults), sim=True, runs_dir=tmp_path / name,
                            pipeline=pipeline or scan_only_pipeline())


def same_dataset(a: Path, b: Path) -> None:
    da, db = load_dataset(a), load_dataset(b)
    assert [f.view_index for f in da.frames] == [f.view_index for f in db.frames]
    # the same poses and the same images: the sim's reading and capture noise are seeded by the view,
    # so a resumed scan (in this process or a new one) captures each view as an uninterrupted one
    assert np.abs(da.poses() - db.poses()).max() < 1e-9
    for i in range(len(da)):
        assert np.array_equal(da.image(i), db.image(i)), f"view {da.frames[i].view_index}: images differ"
    # the sim's ground truth lists the same views
    ta = json.loads((a / "truth.json").read_text())
    assert [c["view_index"] for c in ta["cameras"]] == [f.view_index for f in da.frames]
    assert (ta["frame"], ta["units"], ta["camera_axes"]) == ("base", "m", "opencv")  # truth states its frame


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("ref")
    cell = sim_cell(tmp, "ref")
    try:
        cell.connect()
        assert cell.run_job() is State.DONE
        return cell.run_dir
    finally:
        cell.close()


@pytest.mark.parametrize("fault", ["protective_stop", "disconnect", "stall", "camera_timeout"])
def test_injected_fault_mid_scan_then_resume_matches_an_uninterrupted_scan(tmp_path, reference, fault):
    cell = sim_cell(tmp_path, "runs", **{f"{fault}_at_view": view_at_move(K_FAULT)})
    try:
        cell.connect()
        assert cell.run_job() is State.FAULT
        kind = {"protective_stop": "ProtectiveStop", "disconnect": "ArmDisconnected", "stall": "StaleState",
                "camera_timeout": "CameraTimeout"}[fault]
        assert cell.machine.last_fault.kind == kind
        assert cell.machine.resume_to is State.SCANNING
        # nothing captured is lost: the views before the fault are on disk, valid, with their truth
        ds = load_dataset(cell.run_dir / "scan")
        assert len(ds) == K_FAULT
        meta = json.loads((cell.run_dir / "run.json").read_text())
        assert meta["state"] == "fault" and meta["fault"]["kind"] == kind
        if fault == "protective_stop":
            assert cell.arm.status() is ArmStatus.PROTECTIVE_STOP
            assert cell.resume() is State.FAULT  # software never clears it
            assert cell.arm.status() is ArmStatus.PROTECTIVE_STOP
            cell.arm.clear_protective_stop()  # the test plays the operator at the pendant
        assert cell.resume() is State.DONE
        same_dataset(cell.run_dir / "scan", reference / "scan")
        a, b = (np.array(json.loads((r / "poses.json").read_text())["objects"][0]["base_T_obj"])
                for r in (cell.run_dir, reference))
        assert np.allclose(a, b, rtol=1e-4)  # the later stages ran on the resumed dataset
    finally:
        cell.close()


def test_stop_mid_scan_from_the_ui_thread_then_resume(tmp_path, reference):
    cell = sim_cell(tmp_path, "runs")
    stopper = {}

    def on_msg(m):
        if isinstance(m, Progress) and m.stage == "scan" and m.k == 2 and "t" not in stopper:
            stopper["t"] = threading.Thread(target=cell.stop)
            stopper["t"].start()
            stopper["t"].join()

    cell.channel.subscribe(on_msg)
    try:
        cell.connect()
        assert cell.run_job() is State.STOPPED
        assert len(load_dataset(cell.run_dir / "scan")) == 2
        assert cell.resume() is State.DONE
        same_dataset(cell.run_dir / "scan", reference / "scan")
    finally:
        cell.close()


@pytest.fixture(scope="module")
def headless_run(tmp_path_factory) -> Path:
    """`fitngp run --headless --sim` end to end with the real field, proposals and fit (tiny),
    through a rehearsed protective stop (exit 1) and `fitngp run --headless --resume RUN` (exit 0)."""
    import yaml

    from fitngp.cli import main

    tmp = tmp_path_factory.mktemp("headless")
    cfg = tmp / "tiny.yaml"
    cfg.write_text(yaml.safe_dump({"extends": str(Path(__file__).resolve().parents[1] / "config" / "sim.yaml"),
                                   **TINY, "sim": {"faults": {"protective_stop_at_view": view_at_move(K_FAULT)}}}))
    assert main(["run", "--headless", "--sim", "--config", str(cfg), "--out", str(tmp / "runs")]) == 1
    (run,) = [p for p in (tmp / "runs").iterdir() if p.is_dir()]
    meta = json.loads((run / "run.json").read_text())
    assert meta["state"] == "fault" and meta["fault"]["kind"] == "ProtectiveStop"
    assert len(load_dataset(run / "scan")) == K_FAULT
    # a new process: the operator cleared the stop at the pendant; the run continues where it stopped
    assert main(["run", "--headless", "--sim", "--resume", str(run)]) == 0
    return run


@pytest.mark.slow
def test_headless_sim_run_writes_the_whole_run_folder(headless_run):
    run = headless_run
    for name in ("config.yaml", "run.json", "log.jsonl", "scan/transforms.json", "scan/truth.json",
                 "field/field.pt", "field/report.json", "proposals.json", "poses.json", "report.md"):
        assert (run / name).exists(), name
    poses = json.loads((run / "poses.json").read_text())
    assert poses["frame"] == "base" and poses["units"] == "m" and isinstance(poses["objects"], list)
    for o in poses["objects"]:  # in sim every matched object carries its error against the truth
        assert {"name", "model", "base_T_obj", "position_m", "quaternion_xyzw", "fitness", "margin",
                "symmetry"} <= set(o)
    meta = json.loads((run / "run.json").read_text())
    assert meta["state"] == "done"
    assert len(load_dataset(run / "scan")) == TINY["scan"]["views"]
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    faults = [r for r in log if r.get("kind") == "transition" and r["event"] == "Fault"]
    assert len(faults) == 1 and faults[0]["fault"] == "ProtectiveStop" and faults[0]["hint"]
    assert all(meta["stages"][s]["status"] == "done" for s in ("scan", "field", "propose", "fit"))


@pytest.mark.slow
def test_stop_during_real_training_then_resume_from_the_checkpoint(tmp_path, headless_run):
    from fitngp.cell.pipeline import DEFAULT_STAGES, field_stage

    fired = []

    def field_with_operator(ctx):
        # the operator presses stop (from another thread, as the UI does) at the 3rd training step
        polls = [0]
        should_stop = ctx.should_stop

        def poll():
            polls[0] += 1
            if polls[0] == 3 and not fired:
                fired.append(True)
                t = threading.Thread(target=cell.stop)
                t.start()
                t.join()
            return should_stop()

        ctx.should_stop = poll
        return field_stage(ctx)

    stages = dict(DEFAULT_STAGES)
    stages[Stage.FIELD] = field_with_operator
    cell = Cell.from_config(tiny_config(), sim=True, runs_dir=tmp_path / "runs", pipeline=Pipeline(stages))
    try:
        cell.connect()
        assert cell.run_job() is State.STOPPED
        assert cell.machine.resume_to is State.RECONSTRUCTING
        rep_path = cell.run_dir / "field" / "report.json"
        assert (cell.run_dir / "field" / "field.pt").is_file()  # the checkpoint is on disk
        rep = json.loads(rep_path.read_text())
        assert rep["stopped_by"] == "stopped" and 0 < rep["steps"] < TINY["field"]["max_steps"]
        assert json.loads((cell.run_dir / "run.json").read_text())["stages"]["field"]["status"] == "interrupted"
        assert cell.resume() is State.DONE
        rep = json.loads(rep_path.read_text())
        ref = json.loads((headless_run / "field" / "report.json").read_text())
        assert rep["steps"] == ref["steps"] == TINY["field"]["max_steps"]
        same_dataset(cell.run_dir / "scan", headless_run / "scan")
        assert len(json.loads((cell.run_dir / "poses.json").read_text())["objects"]) == len(
            json.loads((headless_run / "poses.json").read_text())["objects"])
    finally:
        cell.close()


def test_propose_and_fit_stages_on_an_ideal_field_write_poses_with_errors(tmp_path, reference, monkeypatch):
    """The propose and fit stages with the real proposals, fit, scoring and overlays, on the ideal
    density of the scene's true meshes (the fit's test control) instead of a trained field."""
    import shutil

    import fitngp.fitting.field as fieldpkg
    from fitngp.cell.pipeline import StageContext, fit_stage, propose_stage
    from fitngp.cell.progress import Channel
    from fitngp.cell.runs import RunFolder
    from fitngp.fitting.catalogue import load_catalogue
    from fitngp.fitting.ideal import IdealDensity
    from fitngp.sim.truth import load_truth

    cfg = with_overrides(tiny_config(), fit={"hypotheses": 24, "iterations": 40, "overlay_views": 2})
    run = RunFolder.create(tmp_path / "runs", cfg)
    shutil.copytree(reference / "scan", run.scan_dir)
    truth = load_truth(run.scan_dir)
    models = {m.name: m for m in load_catalogue(cfg.resolve(cfg.objects.catalogue), 128).models}
    objs = truth["objects"][:2]  # two objects keep it quick
    ideal = IdealDensity([models[o["model"]].mesh for o in objs], [o["base_T_obj"] for o in objs],
                         table_z=None, voxel=4e-4, eps=4e-4)
    doc = json.loads((run.scan_dir / "truth.json").read_text())
    doc["objects"] = doc["objects"][:2]
    (run.scan_dir / "truth.json").write_text(json.dumps(doc))
    monkeypatch.setattr(fieldpkg, "load_field", lambda *a, **k: ideal)
    ch = Channel()
    for stage, fn in ((Stage.PROPOSE, propose_stage), (Stage.FIT, fit_stage)):
        assert fn(StageContext(cfg, run, None, None, None, ch, stage)) is True
    props = json.loads(run.proposals_path.read_text())["proposals"]
    assert len(props) == 2
    poses = json.loads(run.poses_path.read_text())
    assert poses["objects"], "nothing fitted on the ideal density"
    for o in poses["objects"]:
        assert set(o["error"]) >= {"translation_mm", "rotation_deg"}
        assert o["error"]["translation_mm"] < 5.0
    rep = json.loads((run.root / "fit_report.json").read_text())
    assert rep["truth"]["objects"] == 2 and "missed" in rep["truth"]
    assert list(run.overlays_dir.glob("*.png"))
    text = run.report_path.read_text()
    assert "error mm" in text and "Ground truth: " in text and "overlays/" in text


def test_a_starved_field_fails_its_gate_and_exits_1(tmp_path, capsys):
    """The TINY job's 8-step field with the default quality gates: the job ends failed (exit 1,
    run.json "fault"), with the gate's name and what to try, never "done" with nothing found."""
    import yaml

    from fitngp.cli import main

    tiny = {**TINY, "field": {k: v for k, v in TINY["field"].items() if not k.startswith("gate_")},
            "fit": {k: v for k, v in TINY["fit"].items() if not k.startswith("gate_")}}
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump({"extends": str(Path(__file__).resolve().parents[1] / "config" / "sim.yaml"),
                                   **tiny}))
    assert main(["run", "--headless", "--sim", "--config", str(cfg), "--out", str(tmp_path / "runs")]) == 1
    out = capsys.readouterr().out
    assert "quality gate field.gate_min_psnr_db" in out and "what to do:" in out
    (run,) = [p for p in (tmp_path / "runs").iterdir() if p.is_dir()]
    meta = json.loads((run / "run.json").read_text())
    assert meta["state"] == "fault" and "gate_min_psnr_db" in meta["fault"]["cause"]
    assert meta["stages"]["field"]["status"] == "fault"
    assert (run / "field" / "report.json").is_file()  # the field's results are kept
