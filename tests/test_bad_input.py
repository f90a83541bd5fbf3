"""Bad input is refused before anything moves (issue #25): one line naming the file, the line and
the key where a file is at fault, exit 2, no traceback, no run folder."""

from pathlib import Path

import pytest

from fitngp.cli import main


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

