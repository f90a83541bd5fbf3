"""The command line: no heavy imports on the help path, clear exit codes."""

import subprocess
import sys

from fitngp.cli import main


def test_help_is_light():
    """``fitngp --help`` imports no heavy package (only the handler table is lazy)."""
    code = ("import sys; from fitngp.cli import build_parser; "
            "build_parser().format_help(); "
            "heavy=[m for m in ('torch','cv2','ur_rtde','depthai','textual','trimesh','pinocchio','numpy',"
            "'fitngp.config','fitngp.cell','fitngp.fitting') "
            "if m in sys.modules]; print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    r = subprocess.run([sys.executable, "-m", "fitngp.cli", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "run" in r.stdout and "bench" in r.stdout


def test_bad_config_exits_2(tmp_path, capsys):
    p = tmp_path / "c.yaml"
    p.write_text("scan:\n  radius: -3\n")
    assert main(["config", "--config", str(p)]) == 2
    err = capsys.readouterr().err
    assert f"{p}:2: scan.radius" in err


def test_config_ok(capsys):
    assert main(["config"]) == 0


def test_every_subcommand_has_its_handler():
    import importlib

    from fitngp.cli import HANDLERS, build_parser

    commands = set(build_parser()._subparsers._group_actions[0].choices)
    assert commands == set(HANDLERS)
    for target in HANDLERS.values():
        module, func = target.split(":")
        assert module.startswith("fitngp.cli.") and callable(getattr(importlib.import_module(module), func))


def test_config_before_the_subcommand_is_the_one_checked(tmp_path, capsys):
    """`fitngp --config X config` checks X (it checked sim.yaml)."""
    p = tmp_path / "c.yaml"
    p.write_text("scan:\n  radius: -3\n")
    assert main(["--config", str(p), "config"]) == 2
    assert f"{p}:2: scan.radius" in capsys.readouterr().err
    ok = tmp_path / "ok.yaml"
    ok.write_text("scan:\n  radius: 0.3\n")
    assert main(["--config", str(ok), "config"]) == 0
    assert f"{ok}: ok" in capsys.readouterr().out


def test_a_bad_scene_exits_2_before_any_run_folder(tmp_path, capsys):
    out = tmp_path / "runs"
    assert main(["run", "--headless", "--sim", "--scene", "nosuch", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--scene nosuch: unknown scene" in err and "m8_1" in err and "run folder" not in err
    assert not out.exists()
    assert main(["run", "--headless", "--scene", "m8_1", "--config", "config/ur_oak.yaml"]) == 2
    assert "add --sim" in capsys.readouterr().err


def test_run_help_has_a_description_defaults_and_examples():
    from fitngp.cli import build_parser

    sub = build_parser()._subparsers._group_actions[0].choices["run"]
    text = sub.format_help()
    assert "scan the table" in text and "exit codes" in text and "examples:" in text
    assert "fitngp run --resume" in text and "default: cell.runs_dir" in text and "default: field.budget_s" in text


def test_bench_results_go_under_runs_unless_out_says_otherwise():
    from pathlib import Path

    from fitngp.cli import build_parser
    from fitngp.cli.bench import _out

    for suite in ("paper", "field", "fit", "speed", "realistic"):
        assert _out(build_parser().parse_args(["bench", suite])) == Path("runs/bench") / suite
    assert _out(build_parser().parse_args(["bench", "paper", "--out", "docs/bench"])) == Path("docs/bench")
