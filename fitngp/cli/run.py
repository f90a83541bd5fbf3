"""``fitngp run``: the operator UI on the configured cell, or the whole job headless.

    fitngp run --headless --sim [--scene NAME] [--resume RUN] [--out RUNS_DIR] [--budget SECONDS]
"""

from __future__ import annotations

from pathlib import Path

from fitngp.cell.cell import Cell
from fitngp.cell.headless import run_headless
from fitngp.cell.runs import RunFolder, RunsLock
from fitngp.cli import out_folder
from fitngp.config import load_config, with_overrides


def _load(args):
    resume = Path(args.resume) if args.resume else None
    if resume is not None:
        run = RunFolder.open(resume)
        # the run's own config, unless the user names another one
        config = load_config(args.config or run.config_path, files=True)
        if args.scene and args.scene != config.sim.scene:
            from fitngp.errors import InputError

            raise InputError(f"--resume {resume} --scene {args.scene}: the run scanned scene {config.sim.scene!r}; "
                             "a resume keeps its scene (leave out --scene, or start a new run)")
        if config.arm.driver == "sim" or args.sim:
            # an injected sim fault is the rehearsal the operator just went through: do not replay it
            config = with_overrides(config, sim={"faults": {"protective_stop_at_view": -1, "disconnect_at_view": -1,
                                                            "stall_at_view": -1, "camera_timeout_at_view": -1}})
    else:
        config = load_config(args.config, files=True)
    if args.budget is not None:
        config = with_overrides(config, field={"budget_s": float(args.budget)})
    if args.out:
        config = with_overrides(config, cell={"runs_dir": str(args.out)})
    return config, resume


def _check_scene(args, config) -> None:
    """A bad --scene is bad input (exit 2), found before any run folder is made or device moves."""
    if not args.scene:
        return
    from fitngp.errors import InputError

    if not (args.sim or config.arm.driver == "sim"):
        raise InputError("--scene chooses a simulated scene: add --sim (or use a config with arm.driver: sim)")
    from fitngp.sim.scene import scene_names

    if not Path(args.scene).is_file() and args.scene not in scene_names():
        raise InputError(f"--scene {args.scene}: unknown scene; built-in scenes: {', '.join(scene_names())}, "
                         "or pass a scene YAML file (fitngp sim scenes lists them)")


def cmd_run(args) -> int:
    import sys

    config, resume = _load(args)
    _check_scene(args, config)
    if resume is None:
        runs_dir = out_folder(Path(config.cell.runs_dir), "--out" if args.out else "cell.runs_dir")
    else:
        runs_dir = out_folder(resume.parent, "--resume")
    lock = RunsLock(runs_dir).acquire()
    if lock.took_over is not None:
        print(f"note: took over {lock.path} left by pid {lock.took_over.get('pid', '?')}, which is gone",
              file=sys.stderr)
    try:
        cell = Cell.from_config(config, sim=bool(args.sim), scene=args.scene, runs_dir=runs_dir)
        if not args.headless:
            from fitngp.tui.app import run_app

            try:
                return int(run_app(config, cell, resume_dir=resume) or 0)
            finally:
                cell.close()

        return run_headless(cell, resume_dir=resume)
    finally:
        lock.release()
