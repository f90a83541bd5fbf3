"""``fitngp bench paper|field|fit|speed|realistic [--quick]``: the benchmarks of :mod:`fitngp.bench` and `bench/`."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

from fitngp.errors import InputError

SCRIPTS = Path(__file__).resolve().parents[2] / "bench"


def cmd_bench(args) -> int:
    from fitngp.config import load_config

    if args.suite == "realistic":
        return _realistic(args)
    config = load_config(args.config)
    out = _out(args)
    if args.suite == "paper":
        from fitngp.bench.paper import FULL, QUICK, SMOKE, run_paper

        proto = SMOKE if args.smoke else QUICK if args.quick else FULL
        if args.scenes:
            proto = _replace(proto, scenes=tuple(args.scenes.split(",")))
        if args.seeds:
            proto = _replace(proto, seeds=int(args.seeds))
        if args.budget:
            proto = _replace(proto, budget_s=float(args.budget))
        if args.no_curves:
            proto = _replace(proto, views_curve=(), coverage_curve=())
        if getattr(args, "steps", None) is not None:
            if int(args.steps) < 1:
                raise InputError(f"--steps {args.steps}: pass a number of field steps ≥ 1")
            proto = _replace(proto, max_steps=int(args.steps))
        md = run_paper(config, out, proto, refit=bool(args.refit), jobs=_jobs(args),
                       report_only=bool(args.report), ray=getattr(args, "ray", None))
        print(md.read_text())
        print(f"written: {md} (+ .json, plots)")
        return 0
    if args.suite == "speed":
        from fitngp.bench.speed import resolve_devices, run_speed

        for name in ("scan", "baseline"):
            path = getattr(args, name, None)
            if path and not Path(path).exists():
                raise InputError(f"--{name} {path}: no such file or folder")
        md = run_speed(config, out, quick=args.quick, devices=resolve_devices(getattr(args, "device", None)),
                       scan=Path(args.scan) if getattr(args, "scan", None) else None,
                       baseline=Path(args.baseline) if getattr(args, "baseline", None) else None,
                       cap_s=float(args.budget) if args.budget else None)
        print(md.read_text())
        return 0
    if args.suite == "fit" and getattr(args, "runs", None):
        from fitngp.bench.fit_runs import run_fit_runs

        for r in args.runs:
            if not Path(r).is_dir():
                raise InputError(f"--runs {r}: no such folder")
        # the config: --config where given, else each run's own config.yaml
        md = run_fit_runs(config if getattr(args, "config", None) else None, [Path(r) for r in args.runs], out,
                          threads=int(getattr(args, "threads", 0) or 0))
        print(md.read_text())
        return 0
    script = SCRIPTS / f"{args.suite}_bench.py"
    if not script.is_file():
        raise InputError(f"{script}: the {args.suite} benchmark script is missing from this checkout")
    target = out / "fit.json" if args.suite == "fit" else out  # fit_bench.py writes one JSON file
    argv = [str(script)] + (["--quick"] if args.quick else []) + ["--out", str(target)]
    old = sys.argv
    try:
        sys.argv = argv
        runpy.run_path(str(script), run_name="__main__")
    except SystemExit as e:
        return int(e.code or 0)
    finally:
        sys.argv = old
    return 0


def _realistic(args) -> int:
    """The realistic suite: ``--config`` defaults to config/realistic/cell.yaml, ``--out`` to
    runs/bench/realistic (summaries; renders and runs go under ``cell.runs_dir``)."""
    from fitngp.bench.realistic import FULL, QUICK, REALISTIC_CONFIG, SMOKE, run_realistic
    from fitngp.config import load_config
    from fitngp.sim.pbr import available

    suite = SMOKE if getattr(args, "smoke", False) else QUICK if args.quick else FULL
    if args.scenes:
        suite = _replace(suite, scenes=tuple(args.scenes.split(",")))
    if args.budget:
        suite = _replace(suite, cap_s=float(args.budget))  # the wall-clock cap; the budget is steps
    config = load_config(args.config or REALISTIC_CONFIG)
    if config.sim.render.engine == "pbr" and not available():
        raise InputError("fitngp bench realistic renders with Mitsuba 3: pip install -e \".[pbr]\" "
                         "(or pass a --config with sim.render.engine: raycast)")
    out = _out(args)
    md = run_realistic(config, out, suite, jobs=_jobs(args), ray=getattr(args, "ray", None))
    print(md.read_text())
    print(f"written: {md} (+ .json, plot)")
    return 0


def _jobs(args) -> int:
    jobs = int(getattr(args, "jobs", 1))
    if jobs < 1:
        raise InputError(f"--jobs {jobs}: the number of cases run at once must be at least 1")
    if jobs > 1 and getattr(args, "ray", None):
        raise InputError("--jobs and --ray: choose one (--ray runs as many cases at once as the cluster has CPUs)")
    return jobs


def _out(args) -> Path:
    """``--out``, else ``runs/bench/<suite>`` (the stored results of docs/bench are written there only
    when ``--out`` says so)."""
    return Path(args.out) if args.out else Path("runs") / "bench" / args.suite


def _replace(proto, **kw):
    from dataclasses import replace

    return replace(proto, **kw)
