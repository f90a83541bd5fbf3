"""Bad input is refused before anything moves (issue #25): one line naming the file, the line and
the key where a file is at fault, exit 2, no traceback, no run folder."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from fitngp.cell.runs import LOCK_FILE, RunsLock
from fitngp.cli import main
from fitngp.errors import InputError


def write(tmp_path: Path, text: str, name: str = "cell.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def check_refused(capsys, argv, where: str | None, words: str) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    if where is not None:
        assert where in err, err
    assert words in err, err
    return err


@pytest.mark.parametrize(
    "text, line, key, words",
    [
        ("scan:\n  radius: .nan\n", 2, "scan.radius", "finite number"),
        ("scan:\n  radius: .inf\n", 2, "scan.radius", "finite number"),
        ("cell:\n  workspace_min: [-0.9, .nan, -0.05]\n", 2, "cell.workspace_min.1", "finite number"),
        ("field:\n  voxel_schedule: [0.004, -0.002]\n", 2, "field.voxel_schedule", "> 0"),
        ("field:\n  voxel_schedule: [0.0]\n  schedule_at: [0.0]\n", 2, "field.voxel_schedule", "> 0"),
        ("field:\n  voxel_schedule: []\n  schedule_at: []\n", 2, "field.voxel_schedule", "at least one"),
        ("field:\n  voxel_schedule: [0.004, 0.002, 0.001]\n", 1, "field.schedule_at", "one fraction per"),
        ("field:\n  schedule_at: [0.5, 0.2]\n", 2, "field.schedule_at", "must not decrease"),
        ("field:\n  schedule_at: [0.0, 1.5]\n", 2, "field.schedule_at", "[0, 1)"),
        ("field:\n  device: gpu\n", 2, "field.device", "cuda:N"),
        ("fit:\n  device: cuda:x\n", 2, "fit.device", "cuda:N"),
        ("scan:\n  radius: 0.3\n  radius: 0.4\n", 3, "scan.radius", "duplicate key (first set on line 2)"),
        ("scan:\n  radius: 0.3\nscan:\n  views: 30\n", 3, "scan", "duplicate key"),
        ("scan:\n  views: 10\n", 2, "scan.views", "below min_views = 20"),
        ("scan:\n  views_per_ring: [4, 4, 4, 4]\n", 2, "scan.views_per_ring", "fewer than min_views"),
        ("cell:\n  stages: [scan, feild]\n", 2, "cell.stages", "unknown stage 'feild'"),
        ("camera:\n  hand_eye_file: /nonexistent/he.yaml\n", 2, "camera.hand_eye_file", "no such file"),
        ("objects:\n  catalogue: /nonexistent/objects.yaml\n", 2, "objects.catalogue", "no such file"),
        ("sim:\n  scene: nosuch\n", 2, "sim.scene", "unknown scene"),
        ("cell:\n  stages: [scan, field]\n", 2, "cell.stages", "nothing reads another list"),
        ("cell:\n  stages: [calibrate, scan, field, propose, fit, report]\n", 2, "cell.stages", "always runs"),
        ("sim:\n  faults:\n    fit_device_lost_at: 1.5\n", 3, "sim.faults.fit_device_lost_at", "1"),
        ("field:\n  voxel_schedule: [-0.004]\n  schedule_at: [0.0]\n", 2, "field.voxel_schedule", "> 0"),
    ],
)
def test_fitngp_config_refuses_with_file_line_key(tmp_path, capsys, text, line, key, words):
    p = write(tmp_path, text)
    check_refused(capsys, ["config", "--config", str(p)], f"{p}:{line}: {key}:", words)


def test_the_key_is_pointed_at_in_the_file_that_set_it(tmp_path, capsys):
    write(tmp_path, "objects:\n  catalogue: /nonexistent/objects.yaml\n", "base.yaml")
    p = write(tmp_path, "extends: base.yaml\nscan:\n  radius: 0.3\n")
    check_refused(capsys, ["config", "--config", str(p)], f"{tmp_path / 'base.yaml'}:2: objects.catalogue:",
                  "no such file")


def test_a_bad_catalogue_is_refused_by_fitngp_config(tmp_path, capsys):
    cat = write(tmp_path, "objects:\n  - name: nut\n    mesh: nosuch.ply\n    units: mm\n", "objects.yaml")
    p = write(tmp_path, f"objects:\n  catalogue: {cat}\n")
    check_refused(capsys, ["config", "--config", str(p)], f"{p}:2: objects.catalogue:", str(cat))


def test_the_hand_eye_default_current_and_empty_are_accepted(tmp_path, capsys):
    for value in ("current", "''"):
        p = write(tmp_path, f"camera:\n  hand_eye_file: {value}\n")
        assert main(["config", "--config", str(p)]) == 0, capsys.readouterr().err


def test_a_non_utf8_config_is_one_line(tmp_path, capsys):
    p = tmp_path / "cell.yaml"
    p.write_bytes(b"scan:\n  radius: 0.3\n# caf\xe9\n")
    check_refused(capsys, ["config", "--config", str(p)], f"{p}:3: (encoding):", "UTF-8")


def test_the_field_device_accepts_auto_cpu_cuda_and_an_index(tmp_path, capsys):
    for dev in ("auto", "cpu", "cuda", "cuda:1"):
        p = write(tmp_path, f"field:\n  device: {dev}\n")
        assert main(["config", "--config", str(p)]) == 0, capsys.readouterr().err


@pytest.mark.parametrize("budget", ["nan", "0", "-1", "inf", "soon"])
@pytest.mark.parametrize("command", [["run", "--headless", "--sim"], ["field", "train", "ds"],
                                     ["fit", "ds"]])
def test_a_budget_that_is_no_time_is_refused_at_parse_time(tmp_path, capsys, command, budget):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        main([*command, "--budget", budget, "--out", str(out)])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--budget" in err and "Traceback" not in err
    assert not out.exists()


def test_a_bad_config_stops_fitngp_run_before_any_run_folder(tmp_path, capsys):
    p = write(tmp_path, "field:\n  device: gpu\n")
    out = tmp_path / "runs"
    check_refused(capsys, ["run", "--headless", "--sim", "--config", str(p), "--out", str(out)],
                  f"{p}:2: field.device:", "allowed")
    assert not out.exists()


def test_a_missing_catalogue_stops_fitngp_run_before_the_scan(tmp_path, capsys):
    p = write(tmp_path, "objects:\n  catalogue: /nonexistent/objects.yaml\n")
    out = tmp_path / "runs"
    check_refused(capsys, ["run", "--headless", "--sim", "--config", str(p), "--out", str(out)],
                  f"{p}:2: objects.catalogue:", "no such file")
    assert not out.exists()


# --- tracebacks become one line -------------------------------------------------------------


def test_a_corrupt_run_json_with_resume_is_one_line(tmp_path, capsys):
    run = tmp_path / "runs" / "20261218-100000"
    run.mkdir(parents=True)
    (run / "run.json").write_text('{"stages": {"scan": {"status": "do')
    (run / "config.yaml").write_text("arm:\n  driver: sim\n")
    before = sorted(p.name for p in run.iterdir())
    check_refused(capsys, ["run", "--headless", "--sim", "--resume", str(run)], f"{run / 'run.json'}:",
                  "corrupt run record")
    assert sorted(p.name for p in run.iterdir()) == before  # nothing written, nothing lost
    assert (run / "run.json").read_text() == '{"stages": {"scan": {"status": "do'


def test_out_naming_a_file_is_one_line(tmp_path, capsys):
    f = tmp_path / "runs"
    f.write_text("not a folder")
    check_refused(capsys, ["run", "--headless", "--sim", "--out", str(f)], f"--out {f}:", "is a file")
    check_refused(capsys, ["run", "--headless", "--sim", "--out", str(f / "sub")], f"--out {f / 'sub'}:",
                  "cannot make the folder")
    assert f.read_text() == "not a folder"


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_out_is_one_line(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        check_refused(capsys, ["run", "--headless", "--sim", "--out", str(ro)], f"--out {ro}:", "not writable")
    finally:
        ro.chmod(0o700)


# --- one job at a time in a runs folder -----------------------------------------------------


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_second_job_in_the_same_runs_folder_is_refused(tmp_path, capsys, monkeypatch):
    import fitngp.cli.run as run_cli

    out = tmp_path / "runs"
    seen = {}

    def first_job(cell, resume_dir=None):
        # while the first job runs, a second one (here: the same command again) is refused
        seen["lock"] = json.loads((out / LOCK_FILE).read_text())
        seen["second"] = main(["run", "--headless", "--sim", "--out", str(out)])
        seen["err"] = capsys.readouterr().err
        return 0

    monkeypatch.setattr(run_cli, "run_headless", first_job)
    assert main(["run", "--headless", "--sim", "--out", str(out)]) == 0
    assert seen["lock"]["pid"] == os.getpid() and seen["lock"]["host"] == socket.gethostname()
    assert seen["second"] == 2
    assert "another job is running here" in seen["err"] and f"pid {os.getpid()}" in seen["err"]
    assert len(seen["err"].strip().splitlines()) == 1
    assert not (out / LOCK_FILE).exists()  # released when the job ends


def test_a_job_held_by_another_live_process_is_refused(tmp_path, capsys):
    out = tmp_path / "runs"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (out / LOCK_FILE).write_text(json.dumps({"pid": holder.pid, "host": socket.gethostname()}))
        check_refused(capsys, ["run", "--headless", "--sim", "--out", str(out)], f"pid {holder.pid}",
                      "another job is running here")
        assert [p.name for p in out.iterdir()] == [LOCK_FILE]  # no run folder made
        assert json.loads((out / LOCK_FILE).read_text())["pid"] == holder.pid  # the holder keeps it
    finally:
        holder.kill()
        holder.wait()


def test_a_stale_lock_of_a_dead_process_is_taken_over(tmp_path, capsys, monkeypatch):
    import fitngp.cli.run as run_cli

    out = tmp_path / "runs"
    out.mkdir()
    dead = _dead_pid()
    (out / LOCK_FILE).write_text(json.dumps({"pid": dead, "host": socket.gethostname()}))
    monkeypatch.setattr(run_cli, "run_headless", lambda cell, resume_dir=None: 0)
    assert main(["run", "--headless", "--sim", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"took over {out / LOCK_FILE} left by pid {dead}" in err
    assert not (out / LOCK_FILE).exists()


def test_the_runs_lock_itself(tmp_path):
    lock = RunsLock(tmp_path).acquire()
    assert lock.took_over is None
    with pytest.raises(InputError, match="another job is running here"):
        RunsLock(tmp_path).acquire()
    lock.release()
    again = RunsLock(tmp_path).acquire()  # free again
    (tmp_path / LOCK_FILE).write_text("{garbage")  # a lock nobody can read is no one's
    assert RunsLock(tmp_path).acquire().took_over == {}
    again.release()
    assert not list(tmp_path.glob("*.tmp"))


def _views_of(scan: dict) -> list[int]:
    from fitngp.cell.config import ScanConfig
    from fitngp.cell.scan.viewpoints import select_viewpoints

    return sorted(v.index for v in select_viewpoints(ScanConfig(**scan)))


@pytest.mark.parametrize("fault", ["protective_stop", "disconnect", "stall", "camera_timeout"])
def test_a_fault_at_a_view_that_never_comes_is_refused(tmp_path, capsys, fault):
    # faults are keyed by view index (the view_index of transforms.json): a view the scan's random
    # subset leaves out never comes, nor one past the hemisphere's 78
    chosen = _views_of({"views": 30})
    left_out = next(i for i in range(78) if i not in chosen)
    for at in (left_out, 200):
        p = write(tmp_path, f"scan:\n  views: 30\nsim:\n  faults:\n    {fault}_at_view: {at}\n")
        check_refused(capsys, ["config", "--config", str(p)], f"{p}:5: sim.faults.{fault}_at_view:",
                      f"{at} never comes: view {at} is not one of the scan's 30 views")
    p = write(tmp_path, f"scan:\n  views: 30\nsim:\n  faults:\n    {fault}_at_view: {chosen[7]}\n")
    assert main(["config", "--config", str(p)]) == 0


@pytest.mark.parametrize("fault", ["checkpoint_error_at_step", "device_lost_at_step"])
def test_a_field_fault_past_the_step_budget_is_refused(tmp_path, capsys, fault):
    p = write(tmp_path, f"field:\n  max_steps: 100\nsim:\n  faults:\n    {fault}: 101\n")
    check_refused(capsys, ["config", "--config", str(p)], f"{p}:5: sim.faults.{fault}:", "never comes")


def test_a_resume_may_not_change_the_scene(tmp_path, capsys):
    from fitngp.cell.runs import RunFolder
    from fitngp.config import load_config

    run = RunFolder.create(tmp_path / "runs", load_config(), name="r1")
    before = run.config_path.read_text()
    check_refused(capsys, ["run", "--headless", "--sim", "--resume", str(run.root), "--scene", "m8_2"],
                  f"--resume {run.root} --scene m8_2:", "keeps its scene")
    assert run.config_path.read_text() == before and not (run.root / "scan").exists()


def test_a_transform_that_is_no_rotation_is_refused_when_the_dataset_loads(tmp_path):
    from fitngp.dataset import DatasetError, load_dataset

    (tmp_path / "a.png").write_bytes(b"")
    (tmp_path / "transforms.json").write_text(json.dumps({
        "fl_x": 100, "fl_y": 100, "cx": 32, "cy": 24, "w": 64, "h": 48,
        "frames": [{"file_path": "a.png", "transform_matrix": [[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0.3],
                                                              [0, 0, 0, 1]]}]}))
    with pytest.raises(DatasetError, match=r"frames\[0\].transform_matrix: its 3×3 part is not a rotation"):
        load_dataset(tmp_path)


def test_sim_render_out_naming_a_file_is_one_line(tmp_path, capsys):
    f = tmp_path / "ds"
    f.write_text("not a folder")
    check_refused(capsys, ["sim", "render", "--views", "3", "--out", str(f)], f"--out {f}:", "is a file")
    assert f.read_text() == "not a folder"


def test_out_folder_helper(tmp_path):
    from fitngp.cli import out_folder

    assert out_folder(tmp_path / "a" / "b").is_dir()
    (tmp_path / "f").write_text("x")
    with pytest.raises(InputError, match="is a file"):
        out_folder(tmp_path / "f", "--out")
    with pytest.raises(InputError, match="cannot make the folder"):
        out_folder(tmp_path / "f" / "sub", "--out")


# --- declared symmetries the mesh does not have ----------------------------------------------

MESHES = Path(__file__).resolve().parents[1] / "config" / "meshes"


@pytest.mark.parametrize("mesh, symmetry, what", [
    ("m8_nut", "cyclic:5", "turned 72° about its axis"),
    ("m8_nut", "revolution", "turned 37° about its axis"),
    ("m8_nut", "dihedral:12", "turned 30° about its axis"),
    ("m8x25_hex_bolt", "dihedral:6", "flipped"),  # its head is on one side only
])
def test_a_symmetry_the_mesh_does_not_have_is_refused(tmp_path, capsys, mesh, symmetry, what):
    cat = write(tmp_path, f"objects:\n  - name: part\n    mesh: {MESHES / mesh}.ply\n    units: mm\n"
                          f"    symmetry: {symmetry}\n", "objects.yaml")
    p = write(tmp_path, f"objects:\n  catalogue: {cat}\n")
    err = check_refused(capsys, ["config", "--config", str(p)], f"{p}:2: objects.catalogue: {cat}:5: "
                        "objects[0: part].symmetry:", f"does not have the declared symmetry '{symmetry}'")
    assert what in err


@pytest.mark.parametrize("mesh, symmetry", [("m8_nut", "dihedral:6"), ("m8_nut", "cyclic:3"),
                                            ("m8x25_hex_bolt", "cyclic:6"), ("m8_washer", "revolution_flip")])
def test_a_symmetry_the_mesh_has_is_accepted(tmp_path, capsys, mesh, symmetry):
    cat = write(tmp_path, f"objects:\n  - name: part\n    mesh: {MESHES / mesh}.ply\n    units: mm\n"
                          f"    symmetry: {symmetry}\n", "objects.yaml")
    p = write(tmp_path, f"objects:\n  catalogue: {cat}\n")
    assert main(["config", "--config", str(p)]) == 0, capsys.readouterr().err


# --- a resume keeps what its unfinished stages depend on --------------------------------------

SIM_YAML = Path(__file__).resolve().parents[1] / "config" / "sim.yaml"


def _run_with(tmp_path, done=()):
    from fitngp.cell.machine import Stage
    from fitngp.cell.runs import RunFolder
    from fitngp.config import load_config

    run = RunFolder.create(tmp_path / "runs", load_config(), name="r1")
    for s in done:
        run.mark(Stage(s), "done")
    return run


@pytest.mark.parametrize("text, done, line, key, why", [
    ("scan:\n  radius: 0.35\n", ("scan", "field"), 3, "scan.radius", "the frames on disk were captured with it"),
    ("sim:\n  scene: m8_2\n", ("scan",), 3, "sim.scene", "the frames on disk were captured with it"),
    ("field:\n  max_steps: 99\n", ("scan",), 3, "field.max_steps", "the unfinished field stage depends on it"),
    ("fit:\n  iterations: 7\n", ("scan", "field", "propose"), 3, "fit.iterations",
     "the unfinished fit stage depends on it"),
    ("camera:\n  width: 320\n", (), 3, "camera.width", "the unfinished scan stage depends on it"),
])
def test_a_resume_config_may_not_change_what_an_unfinished_stage_uses(tmp_path, capsys, text, done, line, key, why):
    run = _run_with(tmp_path, done)
    p = write(tmp_path, f"extends: {SIM_YAML}\n{text}", "other.yaml")
    before = run.config_path.read_text()
    check_refused(capsys, ["run", "--headless", "--sim", "--resume", str(run.root), "--config", str(p)],
                  f"{p}:{line}: {key}:", why)
    assert run.config_path.read_text() == before and not (run.root / "scan").exists()  # nothing ran


def test_a_resume_config_applies_only_the_safe_keys_and_says_which(tmp_path, capsys, monkeypatch):
    import fitngp.cli.run as run_cli

    run = _run_with(tmp_path, ("scan", "field"))
    # field.budget_s is safe; field.max_steps is only the finished field's: kept, and said so
    p = write(tmp_path, f"extends: {SIM_YAML}\nfield:\n  budget_s: 42\n  max_steps: 99\n", "other.yaml")
    seen = {}
    monkeypatch.setattr(run_cli, "run_headless", lambda cell, resume_dir=None: seen.update(cfg=cell.config) or 0)
    assert main(["run", "--headless", "--sim", "--resume", str(run.root), "--config", str(p)]) == 0
    err = capsys.readouterr().err
    assert "applies only the keys safe to change: field.budget_s: 600.0 → 42.0" in err
    assert "kept the run's field.max_steps" in err
    assert seen["cfg"].field.budget_s == 42.0 and seen["cfg"].field.max_steps != 99


# --- one job per run folder and per cell ------------------------------------------------------


def test_a_resume_of_a_run_another_live_job_holds_is_refused(tmp_path, capsys):
    run = _run_with(tmp_path, ("scan",))
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (run.root / LOCK_FILE).write_text(json.dumps({"pid": holder.pid, "host": socket.gethostname()}))
        before = sorted(p.name for p in run.root.iterdir())
        check_refused(capsys, ["run", "--headless", "--sim", "--resume", str(run.root)], f"pid {holder.pid}",
                      "this run is held by another job")
        assert sorted(p.name for p in run.root.iterdir()) == before
    finally:
        holder.kill()
        holder.wait()


def test_a_second_job_on_the_same_simulated_cell_is_refused(tmp_path, capsys, monkeypatch):
    """Two jobs on one cell, each with its own runs folder: the second is refused naming the first."""
    import fitngp.cli.run as run_cli

    first_out, second_out = tmp_path / "a", tmp_path / "b"
    seen = {}

    def first_job(cell, resume_dir=None):
        seen["second"] = main(["run", "--headless", "--sim", "--out", str(second_out)])
        seen["err"] = capsys.readouterr().err
        return 0

    monkeypatch.setattr(run_cli, "run_headless", first_job)
    assert main(["run", "--headless", "--sim", "--out", str(first_out)]) == 0
    assert seen["second"] == 2
    err = seen["err"]
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert "the cell sim-sim-cell is in use by another job" in err and f"pid {os.getpid()}" in err
    assert str(first_out) in err  # where the holder writes
    assert not any(p.is_dir() for p in second_out.iterdir())  # no run folder: nothing moved


def test_a_calibration_on_a_cell_a_job_holds_is_refused(tmp_path, capsys):
    from fitngp.cell.runs import CellLock
    from fitngp.config import load_config

    lock = CellLock(load_config(), "elsewhere").acquire()
    try:
        check_refused(capsys, ["calibrate", "--headless", "--sim", "--out", str(tmp_path / "cal")], None,
                      "the cell sim-sim-cell is in use by another job")
        assert not (tmp_path / "cal").exists()
    finally:
        lock.release()


def test_a_stale_cell_lock_is_taken_over_with_a_note(tmp_path, capsys, monkeypatch):
    import fitngp.cli.run as run_cli
    from fitngp.cell.runs import CellLock
    from fitngp.config import load_config

    lock = CellLock(load_config())
    dead = _dead_pid()
    lock.path.parent.mkdir(parents=True, exist_ok=True)
    lock.path.write_text(json.dumps({"pid": dead, "host": socket.gethostname()}))
    monkeypatch.setattr(run_cli, "run_headless", lambda cell, resume_dir=None: 0)
    assert main(["run", "--headless", "--sim", "--out", str(tmp_path / "runs")]) == 0
    assert f"took over {lock.path} left by pid {dead}, which is gone" in capsys.readouterr().err
    assert not lock.path.exists()
