"""``fitngp bench speed``: how long each part of the job takes on this machine.

One whole job on the simulated cell through the cell's own stages, timed stage by stage, plus
the scan's arm time from its plan and the renderer's time per view (the simulated camera stands
in for a real camera, so its time is not part of a real cell's job). CPU, and CUDA when torch
sees a GPU (the field and the fit run on ``field.device``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from fitngp.bench.store import machine_stamp, markdown_table, write_report


def run_speed(config: Any, out: Path, quick: bool = False) -> Path:
    from fitngp.bench.paper import _device
    from fitngp.cell.cell import Cell
    from fitngp.cell.machine import Stage, State
    from fitngp.options import with_overrides

    out = Path(out)
    w, h, budget = (320, 240, 30.0) if quick else (640, 480, 180.0)
    cfg = with_overrides(config, camera={"width": w, "height": h}, field={"budget_s": budget})
    work = out / "speed_work"
    cell = Cell.from_config(cfg, sim=True, runs_dir=work)
    t0 = time.time()
    try:
        cell.connect()
        state = cell.run_job(Stage.SCAN)
    finally:
        cell.close()
    wall = time.time() - t0
    run = cell.run_dir
    if state is not State.DONE or run is None:
        raise RuntimeError(f"the timed job ended in {state.value}: see {run}")
    meta = json.loads((run / "run.json").read_text())
    stages = {k: v.get("seconds") for k, v in meta["stages"].items()}
    field = json.loads((run / "field" / "report.json").read_text())
    fit = json.loads((run / "fit_report.json").read_text())
    from fitngp.cell.scan import plan_scan

    plan = plan_scan(cfg, cfg.arm.home)
    rows = speed_rows(stages, field, fit, plan.arm_time_s, len(plan.moves), (w, h), wall)
    stamp = machine_stamp(_device())
    raw = {"stages_s": stages, "wall_s": wall, "field": {k: field.get(k) for k in (
        "steps", "rays_per_s", "samples_per_s", "samples_per_ray", "held_out_psnr", "occupied_fraction", "device")},
        "fit": {k: fit.get(k) for k in ("seconds", "results", "proposals", "point_lookups")},
        "fit_s_per_object": fit_seconds_per_object(fit),
        "scan_arm_time_s": plan.arm_time_s, "resolution": [w, h], "budget_s": budget, "run": str(run)}
    return write_report(out, "speed" + ("_quick" if quick else ""), "fitngp bench speed", stamp,
                        [("Stages", markdown_table(["what", "time", "detail"], rows))], raw)


def fit_seconds(fit: dict) -> float:
    """The fit's own time from a ``fit_report.json``: its ``seconds`` is a dict of stages (bake,
    optimise, polish, spin, total) as the fitter writes it; a bare number is taken as the total."""
    secs = fit.get("seconds")
    if isinstance(secs, dict):
        return float(secs.get("total", float("nan")))
    return float(secs) if secs is not None else float("nan")


def fit_seconds_per_object(fit: dict) -> float:
    return fit_seconds(fit) / max(1, int(fit.get("results", 0)))


def speed_rows(stages: dict, field: dict, fit: dict, arm_time_s: float, n_views: int,
               resolution: tuple[int, int], wall_s: float) -> list[list[str]]:
    """The table of ``fitngp bench speed`` from a job's stage times, field report and fit report."""
    w, h = resolution
    secs = fit.get("seconds")
    parts = secs if isinstance(secs, dict) else {}
    split = ", ".join(f"{k} {v:.1f} s" for k, v in parts.items() if k != "total")
    return [
        ["scan: arm time (trajectories + settle + capture, planned)", f"{arm_time_s:.1f} s", f"{n_views} views"],
        ["scan: wall time in sim (incl. rendering)", f"{stages.get('scan', 0):.1f} s", f"{w}×{h}, 3×3 AA"],
        ["field: training (budget)", f"{stages.get('field', 0):.1f} s",
         f"{field.get('steps')} steps, PSNR {field.get('held_out_psnr', float('nan')):.2f} dB"],
        ["field: rays/s", f"{field.get('rays_per_s', float('nan')):.0f}",
         f"{field.get('samples_per_s', float('nan')):.0f} samples/s, {field.get('samples_per_ray')} per ray"],
        ["proposals", f"{stages.get('propose', 0):.1f} s", f"{fit.get('proposals')} clusters"],
        ["fit (all objects, one batch) + report", f"{stages.get('fit', 0):.1f} s",
         f"{fit.get('results')} objects, {fit_seconds(fit):.1f} s fitting = {fit_seconds_per_object(fit):.1f} s/object"
         + (f" ({split})" if split else "")],
        ["whole job (wall)", f"{wall_s:.1f} s", f"device {field.get('device')}"],
    ]
