"""``fitngp calibrate [--headless] [--sim] [--out DIR]``: camera intrinsics and the eye-in-hand
calibration, headless (every step, then the report) or in the operator UI's wizard."""

from __future__ import annotations

from pathlib import Path

from fitngp.cell.calibrate import calibrate_configured, wizard_flow
from fitngp.cell.cell import Cell
from fitngp.config import load_config, with_overrides


def cmd_calibrate(args) -> int:
    config = load_config(args.config)
    if args.sim:
        config = with_overrides(config, arm={"driver": "sim"}, camera={"driver": "sim"})
    if args.out:  # the wizard saves where the headless run would
        config = with_overrides(config, calibration={"out": str(Path(args.out).resolve())})
    from fitngp.cell.runs import CellLock

    lock = CellLock(config, "calibration").acquire()  # calibration moves the arm: one job per cell
    if lock.took_over_line():
        import sys

        print(lock.took_over_line(), file=sys.stderr)
    try:
        return _calibrate(args, config)
    finally:
        lock.release()


def _calibrate(args, config) -> int:
    if not args.headless:
        # the operator UI on the cell; its calibration wizard drives wizard_flow(cell)
        from fitngp.tui.app import run_app

        cell = Cell.from_config(config, sim=bool(args.sim))
        return int(run_app(config, cell, calibration_flow=wizard_flow, start="calibrate") or 0)

    out = config.output(config.calibration.out)

    def progress(k: int, n: int, message: str) -> None:
        print(f"[{k:2d}/{n}] {message}", flush=True)

    outcome = calibrate_configured(config, out, progress=progress, log=lambda s: print(s, flush=True))
    print(outcome.report)
    print("")
    for name, path in outcome.files.items():
        print(f"wrote {name}: {path}")
    print("timings: " + ", ".join(f"{k} {v:.1f}" for k, v in outcome.timings.items()))
    return 0
