"""``fitngp run``: the operator UI on the configured cell, or the whole job headless.

    fitngp run --headless --sim [--scene NAME] [--resume RUN] [--out RUNS_DIR] [--budget SECONDS]

One job at a time on a runs folder, on a run folder and on a cell (its arm, or one simulated
cell): each is locked for the whole job (:mod:`fitngp.cell.runs`), and a second job is refused
naming the one that holds it.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

from fitngp.cell.cell import Cell
from fitngp.cell.headless import ForcedExit, run_headless
from fitngp.cell.runs import JOB_STAGES, CellLock, JobLock, RunFolder, RunLock, RunsLock
from fitngp.cli import out_folder
from fitngp.config import load_config, resume_config, with_overrides


def _note(line: str) -> None:
    import sys

    print(line, file=sys.stderr)


def _load(args):
    resume = Path(args.resume) if args.resume else None
    if resume is not None:
        run = RunFolder.open(resume)
        config = load_config(run.config_path, files=True)  # the run's own config
        if args.scene and args.scene != config.sim.scene:
            from fitngp.errors import InputError

            raise InputError(f"--resume {resume} --scene {args.scene}: the run scanned scene {config.sim.scene!r}; "
                             "a resume keeps its scene (leave out --scene, or start a new run)")
        if config.arm.driver == "sim" or args.sim:
            # an injected sim fault is the rehearsal the operator just went through: do not replay it
            off = {f: -1 for f in type(config.sim.faults).__dataclass_fields__}
            config = with_overrides(config, sim={"faults": off})
        if args.config:
            done = {s.value for s in JOB_STAGES if run.is_done(s)}
            config, applied, kept = resume_config(config, args.config, done)
            if applied:
                _note(f"note: --config {args.config} on resume applies only the keys safe to change: "
                      + "; ".join(applied))
            if kept:
                _note(f"note: --config {args.config}: kept the run's {', '.join(kept)} (only finished stages "
                      "use them)")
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
    import os
    import sys

    config, resume = _load(args)
    _check_scene(args, config)
    if args.sim:
        config = with_overrides(config, arm={"driver": "sim"}, camera={"driver": "sim"})
    if resume is None:
        runs_dir = out_folder(Path(config.cell.runs_dir), "--out" if args.out else "cell.runs_dir")
    else:
        runs_dir = out_folder(resume.parent, "--resume")
    locks: list[JobLock] = []
    try:
        # the runs folder, the run being resumed, the cell's devices: refused before anything moves
        wanted: list[JobLock] = [RunsLock(runs_dir)]
        if resume is not None:
            wanted.append(RunLock(resume))
        wanted.append(CellLock(config, str(runs_dir)))
        for lock in wanted:
            locks.append(lock.acquire())
            if lock.took_over_line():
                _note(lock.took_over_line() or "")
        cell = Cell.from_config(config, sim=bool(args.sim), scene=args.scene, runs_dir=runs_dir)
        if not args.headless:
            from fitngp.tui.app import run_app

            try:
                return int(run_app(config, cell, resume_dir=resume) or 0)
            finally:
                cell.close()
        return run_headless(cell, resume_dir=resume)
    except ForcedExit as e:
        for lock in reversed(locks):
            with contextlib.suppress(OSError):
                lock.release()
        locks = []
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(e.code)  # the stage's thread is cut short: nothing waits for it
    finally:
        for lock in reversed(locks):
            lock.release()
