"""The ``fitngp`` command line: the one layer that parses arguments, loads the composed config
(:mod:`fitngp.config`) and calls into the cell, the fit, the simulator, the UI and the benchmarks.

Every subcommand's handler lives in a module of this package (``fitngp.cli.run:cmd_run``, ...).
Only the standard library is imported here: a handler's module is imported when its subcommand
runs, so ``fitngp --help`` answers at once (no torch, OpenCV or vendor SDK).
Exit codes: 0 done, 1 the job failed (the message says why), 2 bad usage or bad input.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# subcommand → "module:function"; the function takes the parsed args and returns an exit code
HANDLERS = {
    "run": "fitngp.cli.run:cmd_run",
    "calibrate": "fitngp.cli.calibrate:cmd_calibrate",
    "sim": "fitngp.cli.sim:cmd_sim",
    "field": "fitngp.cli.field:cmd_field",
    "fit": "fitngp.cli.fit:cmd_fit",
    "bench": "fitngp.cli.bench:cmd_bench",
    "config": "fitngp.cli.config:cmd_config",
}


def steps(text: str) -> int:
    """An argparse type: a whole number of steps ≥ 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number of steps") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: pass a number of steps ≥ 1")
    return value


def seconds(text: str) -> float:
    """An argparse type: a finite number of seconds > 0 (``nan``, ``inf``, 0 and negatives are refused,
    exit 2, instead of a field that trains 0 steps and reports "done")."""
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r}: pass a finite number of seconds > 0")
    return value


def out_folder(path, flag: str = "--out"):
    """``path`` as a folder to write into, made if need be: a file there, a folder that cannot be
    made or one that is not writable is bad input (InputError, exit 2) before any work starts."""
    import os
    from pathlib import Path

    from fitngp.errors import InputError

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{flag} {path}: is a file, not a folder; name a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"{flag} {path}: cannot make the folder ({e.strerror}); name a writable folder") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise InputError(f"{flag} {path}: not writable; name a folder you can write to")
    return path


def _add_config(p: argparse.ArgumentParser, top: bool = False) -> None:
    # a subcommand's --config defaults to SUPPRESS so that `fitngp --config X config` keeps X
    p.add_argument("--config", metavar="FILE", default=None if top else argparse.SUPPRESS,
                   help="cell configuration YAML (default: config/sim.yaml, the simulated cell)")


RUN_DESCRIPTION = """Run the cell's job: scan the table with the wrist camera, train the radiance field, propose where
the objects are and fit their models; the run folder (RUNS_DIR/<timestamp>/) gets poses.json,
overlays and report.md. Without --headless: the operator UI (STOP: space or escape).

exit codes: 0 done; 1 the job failed (a fault, a failed quality gate; the message says what to
do and how to resume); 2 bad usage or bad input (an unknown --scene, a bad config); 130 stopped
by Ctrl-C (headless: the run stays resumable)."""

RUN_EPILOG = """examples:
  fitngp run --sim                              the operator UI on the simulated cell
  fitngp run --headless --sim --scene m8_1      the whole job, no UI, on a built-in scene
  fitngp run --headless --sim --budget 60       a shorter field (60 s cap)
  fitngp run --resume runs/20261218-093000      continue a run that stopped (UI: press r)
  fitngp run --sim --out /data/runs             run folders under /data/runs
  fitngp sim scenes                             list the built-in scenes"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fitngp",
        description="Find the 6-DoF poses of known objects on a table with a wrist camera "
                    "(scan, radiance field, Fit-NGP fit). With no subcommand: the operator UI.")
    _add_config(parser, top=True)
    parser.add_argument("--version", action="version", version="fitngp 0.1.0")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("run", help="run the cell: the operator UI, or the whole job headless",
                       description=RUN_DESCRIPTION, epilog=RUN_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_config(p)
    p.add_argument("--headless", action="store_true", help="no UI: print progress and results (default: the UI)")
    p.add_argument("--sim", action="store_true",
                   help="use the simulated arm and camera (default: the config's drivers)")
    p.add_argument("--scene", metavar="NAME",
                   help="simulated scene: a built-in name (fitngp sim scenes) or a scene YAML (default: sim.scene, "
                        "'default')")
    p.add_argument("--resume", metavar="RUN_DIR",
                   help="continue a run that stopped, in its folder, on its own config (default: a new run)")
    p.add_argument("--out", metavar="RUNS_DIR",
                   help="folder for run folders (default: cell.runs_dir, runs/ under the current folder)")
    p.add_argument("--budget", metavar="SECONDS", type=seconds,
                   help="field training wall-clock cap (default: field.budget_s)")

    p = sub.add_parser("calibrate", help="camera intrinsics and eye-in-hand calibration (wizard)")
    _add_config(p)
    p.add_argument("--headless", action="store_true", help="no UI: run every step and print the report")
    p.add_argument("--sim", action="store_true", help="use the simulated cell")
    p.add_argument("--out", metavar="DIR",
                   help="folder for the result (default: calibration.out, runs/calibration under the current folder)")

    p = sub.add_parser("sim", help="the simulated cell: render datasets with ground truth")
    _add_config(p)
    ss = p.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    r = ss.add_parser("render", help="render a scan of a scene: images, poses as believed, ground truth")
    _add_config(r)
    r.add_argument("--scene", metavar="NAME", help="scene name or scene YAML")
    r.add_argument("--views", metavar="N", type=int, help="number of views (default: the scan's)")
    r.add_argument("--width", type=int, help="image width (default: camera.width)")
    r.add_argument("--height", type=int, help="image height (default: camera.height)")
    r.add_argument("--out", metavar="DIR", required=True, help="output dataset folder")
    r = ss.add_parser("scenes", help="list the built-in scenes")
    _add_config(r)
    r = ss.add_parser("parts", help="write the procedural parts as mesh files")
    _add_config(r)
    r.add_argument("--out", metavar="DIR", required=True)

    p = sub.add_parser("field", help="the radiance field: train, render, export a mesh")
    _add_config(p)
    fs = p.add_subparsers(dest="field_command", metavar="FIELD_COMMAND")
    r = fs.add_parser("train", help="train a field on a posed-image dataset")
    _add_config(r)
    r.add_argument("dataset", metavar="DATASET")
    r.add_argument("--out", metavar="DIR", required=True)
    r.add_argument("--budget", metavar="SECONDS", type=seconds, help="wall-clock budget (default: field.budget_s)")
    r.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    r = fs.add_parser("render", help="render colour and depth from a trained field")
    _add_config(r)
    r.add_argument("field_dir", metavar="FIELD_DIR")
    r.add_argument("--dataset", metavar="DATASET", help="render this dataset's views (default: the training set)")
    r.add_argument("--out", metavar="DIR", required=True)
    r = fs.add_parser("export-mesh", help="marching-cubes mesh (PLY) of a trained field")
    _add_config(r)
    r.add_argument("field_dir", metavar="FIELD_DIR")
    r.add_argument("--out", metavar="FILE", required=True)
    r.add_argument("--voxel", type=float, default=0.0005, help="voxel size, m")

    p = sub.add_parser("fit", help="fit object models to a posed-image dataset")
    _add_config(p)
    p.add_argument("dataset", metavar="DATASET")
    p.add_argument("--objects", metavar="OBJECTS.yaml", help="object catalogue (default: objects.catalogue)")
    p.add_argument("--out", metavar="DIR", required=True)
    p.add_argument("--field", metavar="DIR", help="use this trained field instead of training one")
    p.add_argument("--truth", metavar="TRUTH.json", help="ground truth: print the errors")
    p.add_argument("--budget", metavar="SECONDS", type=seconds, help="field training wall-clock cap")
    p.add_argument("--steps", metavar="N", type=steps, help="field training step budget (default: field.max_steps)")

    p = sub.add_parser("bench", help="benchmarks: the paper's tables, speed")
    _add_config(p)
    p.add_argument("suite", choices=("paper", "field", "fit", "speed", "realistic"))
    p.add_argument("--quick", action="store_true", help="a CI-sized smoke run")
    p.add_argument("--out", metavar="DIR", help="where results go (default: runs/bench/SUITE)")
    p.add_argument("--scenes", metavar="A,B", help="paper: scenes to run (default m8_1..m8_4)")
    p.add_argument("--seeds", metavar="N", type=int, help="paper: seeds per curve point")
    p.add_argument("--budget", metavar="SECONDS", type=seconds,
                   help="paper: field budget per case; realistic, speed: the field's wall-clock cap "
                        "(their budget is steps)")
    p.add_argument("--steps", metavar="N", type=int,
                   help="paper: a step budget of N field steps per case, --budget its wall-clock cap (the same "
                        "case on any machine; default: the protocol's wall-clock budget)")
    p.add_argument("--no-curves", action="store_true", help="paper: only the main table and ablations")
    p.add_argument("--refit", action="store_true",
                   help="paper: propose and fit every case again on its stored field (after a change to the fit)")
    p.add_argument("--jobs", metavar="N", type=int, default=1,
                   help="paper, realistic: run N cases at once in worker processes (each with cores/N threads)")
    p.add_argument("--ray", metavar="ADDRESS",
                   help="paper, realistic: run each case as a Ray task on this cluster (host:port, or 'local' to "
                        "start one here); needs the cluster extra (pip install -e \".[cluster]\")")
    p.add_argument("--report", action="store_true",
                   help="paper: run nothing; write the report from the cases stored so far")
    p.add_argument("--runs", metavar="RUN", nargs="+",
                   help="fit: refit these finished run folders on their stored fields and proposals and print each "
                        "stage's seconds (bake, optimise, polish, spin from the field and from the views), per object, "
                        "and the errors against the truth (default --config: each run's own config.yaml)")
    p.add_argument("--threads", metavar="N", type=int, default=0, help="fit --runs: torch threads (0: torch's default)")
    p.add_argument("--device", metavar="D[,D]",
                   help="speed: cpu, cuda, cuda:N or a comma list (default: cpu, and cuda when torch sees a GPU)")
    p.add_argument("--scan", metavar="DIR",
                   help="speed: time the field and the fit on this stored scan (DIR/scan of an earlier run) "
                        "instead of scanning the simulated cell")
    p.add_argument("--baseline", metavar="SPEED.json",
                   help="speed: put the devices of this stored run (another machine) beside the new ones")
    p.add_argument("--smoke", action="store_true", help=argparse.SUPPRESS)

    p = sub.add_parser("config", help="check a config file, or show every key with its default")
    _add_config(p)
    p.add_argument("--show", action="store_true", help="print every section and key with defaults and docs")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    command = args.command or "run"
    if args.command is None:
        args = parser.parse_args(["run", *(argv if argv is not None else sys.argv[1:])])
    target = HANDLERS[command]
    module_name, func_name = target.split(":")
    handler = getattr(importlib.import_module(module_name), func_name)
    return _run(handler, args)


def _run(handler, args) -> int:
    from fitngp.errors import InputError, JobFailed
    from fitngp.options import ConfigError

    try:
        return int(handler(args) or 0)
    except (ConfigError, InputError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except JobFailed as e:
        print(f"failed: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # driver faults and data errors from deeper layers
        from fitngp.dataset import DatasetError
        from fitngp.drivers.base import DriverFault

        if isinstance(e, DatasetError):
            print(f"error: {e}", file=sys.stderr)
            return 2
        if isinstance(e, DriverFault):
            print(f"failed: {e}", file=sys.stderr)
            return 1
        raise

