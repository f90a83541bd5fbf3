"""``fitngp bench speed``: how long each part of the job takes, on each device, and what it reached.

One scan of the simulated cell (the cell's own scan stage: plan, IK, trajectories, rendering),
then the field, the proposals and the fit through the cell's own stage functions, once per
device (``cpu``, ``cuda``: the field and the fit run on ``field.device``). Beside each time is
what that stage reached: the field's steps against its step budget (``field.max_steps``, so a
fast and a slow machine train the same field; ``field.budget_s`` is only a wall-clock cap, and a
field it stopped says so), the held-out PSNR, the objects found and their median error against
the simulator's truth.

The scan is stored in ``OUT/scan/`` with its planned arm time (``scan.json``), so a machine
without the arm simulator's packages (pinocchio, ruckig: a bare GPU machine) runs the field and
the fit on a scan made elsewhere (``--scan DIR``, :func:`run_speed`'s ``scan``); the scan's row
then names the machine that made it. ``--baseline speed.json`` puts the devices of a stored run
(another machine) beside the new ones in one table.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fitngp.bench.store import machine_stamp, markdown_table, write_report

QUICK_SIZE = (320, 240, 200, 20)
"""``--quick``: 320×240 images, a 200-step global field and 20 steps per local field."""

STAGES = ("field", "propose", "fit")
SCAN_META = "scan.json"


def resolve_devices(spec: str | None) -> list[str]:
    """``--device``: ``cpu``, ``cuda``, ``cuda:N`` or a comma list; ``auto`` / None is ``cpu`` and
    ``cuda`` when torch sees a GPU. Raises InputError for CUDA where torch has none."""
    import torch

    from fitngp.errors import InputError

    if spec in (None, "", "auto"):
        return ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    devices = [d.strip() for d in str(spec).split(",") if d.strip()]
    for d in devices:
        if d != "cpu" and not (d == "cuda" or (d.startswith("cuda:") and d[5:].isdigit())):
            raise InputError(f"--device {d}: expected cpu, cuda, cuda:N or a comma list of them")
        if d.startswith("cuda") and not torch.cuda.is_available():
            raise InputError(f"--device {d}: torch {torch.__version__} sees no CUDA GPU here "
                             "(torch.cuda.is_available() is False); use --device cpu")
    return devices


CAP_S = 3600.0
"""The field's default wall-clock cap here: far above what its steps take, because the field's
schedules (resolution, pose refinement, local fields) follow the larger of the step and the time
fraction, so a cap within reach lets the clock change the field (docs/bench/README.md)."""


def speed_config(config: Any, quick: bool = False, cap_s: float | None = None) -> Any:
    """The job's config as the benchmark runs it: the step budget of the config (``--quick``: a
    smaller one at 320×240), ``cap_s`` as the wall-clock cap (default :data:`CAP_S`), and the
    quality gates off (a benchmark reports what the field and the fit reached, however poor; the
    table shows the steps and the PSNR the gates would judge)."""
    from fitngp.options import with_overrides

    field: dict[str, Any] = {"gate_min_psnr_db": 0, "gate_min_step_fraction": 0, "gate_max_occupied": 1}
    overrides: dict[str, Any] = {"fit": {"gate_min_objects": 0}}
    if quick:
        w, h, steps, local = QUICK_SIZE
        overrides["camera"] = {"width": w, "height": h}
        field.update(max_steps=steps, local_steps=local)
    field["budget_s"] = float(cap_s if cap_s is not None else CAP_S)
    return with_overrides(config, field=field, **overrides)


def make_scan(cfg: Any, root: Path, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Scan the simulated cell's scene into the run folder ``root`` (replaced) and write its
    ``scan.json``: the scan's wall time, the planned arm time and the machine."""
    from fitngp.bench.paper import scan_with
    from fitngp.cell.cell import Cell
    from fitngp.cell.scan import plan_scan
    from fitngp.io import atomic_write_json

    cell = Cell.from_config(cfg, sim=True, runs_dir=root.parent)
    t0 = time.time()
    scan_with(cell, cfg.sim.scene, root)
    wall = time.time() - t0
    plan = plan_scan(cfg, cfg.arm.home)
    stamp = machine_stamp()
    meta = {"scan_wall_s": round(wall, 2), "arm_time_s": round(float(plan.arm_time_s), 2), "views": len(plan.moves),
            "resolution": [int(cfg.camera.width), int(cfg.camera.height)], "scene": str(cfg.sim.scene),
            "made_on": {k: stamp[k] for k in ("cpu", "cores", "commit", "date")}}
    atomic_write_json(root / SCAN_META, meta)
    log(f"scanned {meta['views']} views in {wall:.1f} s")
    return meta


def webp_scan(scan_data: Path) -> tuple[int, int]:
    """Re-encode a scan's PNG images as lossless WebP, in place (``transforms.json`` follows): the
    same pixels, checked image by image, about 18% smaller (the demo scan: 49 → 40 MiB), for a
    scan carried to a machine with little transfer room. Returns the bytes before and after."""
    import cv2
    import numpy as np

    from fitngp.io import atomic_write_json

    doc = json.loads((scan_data / "transforms.json").read_text())
    before = after = 0
    for f in doc["frames"]:
        src = scan_data / f["file_path"]
        if src.suffix.lower() != ".png":
            continue
        img = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise RuntimeError(f"{src}: not a readable image")
        ok, buf = cv2.imencode(".webp", img, [cv2.IMWRITE_WEBP_QUALITY, 101])   # > 100: lossless
        back = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if ok else None
        if back is None or not np.array_equal(back, img):
            raise RuntimeError(f"{src}: this OpenCV cannot write it as lossless WebP")
        dst = src.with_suffix(".webp")
        dst.write_bytes(buf.tobytes())
        before += src.stat().st_size
        after += dst.stat().st_size
        f["file_path"] = str(Path(f["file_path"]).with_suffix(".webp"))
        src.unlink()
    atomic_write_json(scan_data / "transforms.json", doc)
    return before, after


def read_scan(path: Path) -> tuple[Path, dict[str, Any]]:
    """A stored scan: a run folder whose scan is done (``OUT/scan`` of an earlier run) or a
    dataset folder (``transforms.json``); returns the dataset folder and its ``scan.json`` (empty
    where none was written)."""
    from fitngp.errors import InputError

    path = Path(path)
    for root, data in ((path, path / "scan"), (path.parent, path)):
        if (data / "transforms.json").is_file():
            meta_p = root / SCAN_META
            return data, (json.loads(meta_p.read_text()) if meta_p.is_file() else {})
    raise InputError(f"--scan {path}: no scan here (expected a run folder with scan/transforms.json, as "
                     "`fitngp bench speed --out DIR` leaves in DIR/scan, or a dataset folder)")


def time_stages(cfg: Any, scan_data: Path, work: Path, device: str,
                log: Callable[[str], None] = print) -> dict[str, Any]:
    """Field, proposals and fit on ``device`` on a copy of the scan, each stage timed; through the
    cell's stage functions (no arm or camera: those stages never touch them)."""
    from fitngp.bench.paper import subset_dataset, view_indices
    from fitngp.cell.machine import Stage
    from fitngp.cell.pipeline import DEFAULT_STAGES, StageContext
    from fitngp.cell.progress import Channel
    from fitngp.cell.runs import RunFolder
    from fitngp.options import with_overrides

    dcfg = with_overrides(cfg, field={"device": device}, fit={"device": "auto"})  # the fit follows the field
    name = device.replace(":", "")
    if (work / name).exists():
        import shutil

        shutil.rmtree(work / name)
    run = RunFolder.create(work, dcfg, name=name)
    subset_dataset(scan_data, run.scan_dir, view_indices(scan_data))
    run.mark(Stage.SCAN, "done")
    channel = Channel()
    seconds: dict[str, float] = {}
    for stage in (Stage.FIELD, Stage.PROPOSE, Stage.FIT):
        ctx = StageContext(dcfg, run, None, None, None, channel, stage)  # type: ignore[arg-type]
        run.mark(stage, "running")
        t0 = time.time()
        if not DEFAULT_STAGES[stage](ctx):
            raise RuntimeError(f"the {stage.value} stage stopped early in {run.root}")
        seconds[stage.value] = round(time.time() - t0, 2)
        run.mark(stage, "done", seconds=seconds[stage.value])
        log(f"  {device}: {stage.value} {seconds[stage.value]:.1f} s")
    field = json.loads((run.field_dir / "report.json").read_text())
    fit = json.loads((run.root / "fit_report.json").read_text())
    # the run folder relative to speed.json's folder: the JSON names no machine's path
    return {"device": device, "stages_s": seconds, "run": f"{work.name}/{run.root.name}",
            "field": {k: field.get(k) for k in ("device", "steps", "stopped_by", "elapsed_s", "rays_per_s",
                                                 "samples_per_s", "samples_per_ray", "held_out_psnr",
                                                 "occupied_fraction")},
            "local_fields": [{k: lf.get(k) for k in ("steps", "stopped_by", "seconds")}
                             for lf in field.get("local_fields", [])],
            "budget": {"max_steps": int(dcfg.field.max_steps), "local_steps": int(dcfg.field.local_steps),
                       "cap_s": float(dcfg.field.budget_s)},
            "fit": {"seconds": fit.get("seconds"), "results": fit.get("results"), "proposals": fit.get("proposals")},
            "truth": {k: (fit.get("truth") or {}).get(k) for k in (
                "objects", "found", "wrong_model", "phantoms", "median_translation_mm", "median_rotation_deg",
                "pairs_median_mm", "pairs_median_deg")}}


def run_speed(config: Any, out: Path, quick: bool = False, devices: list[str] | None = None,
              scan: Path | None = None, baseline: Path | None = None, cap_s: float | None = None,
              log: Callable[[str], None] = print) -> Path:
    """Scan once (or take the stored ``scan``), then time the field, proposals and fit on each of
    ``devices`` (default: cpu, and cuda when present); write ``OUT/speed[_quick].md`` and ``.json``.
    ``baseline``: a stored ``speed.json`` whose devices stand beside these in the table."""
    from fitngp.bench.paper import _device

    out = Path(out)
    devices = devices or resolve_devices(None)
    cfg = speed_config(config, quick, cap_s)
    if scan is None:
        root = out / "scan"
        make_scan(cfg, root, log)
        scan_data, scan_meta = read_scan(root)
        scan_meta["stored"] = False
    else:
        scan_data, scan_meta = read_scan(Path(scan))
        scan_meta["stored"] = True
    load = [_load()]
    runs = []
    for d in devices:
        runs.append(time_stages(cfg, scan_data, out / "work", d, log))
        load.append(_load())
    stamp = machine_stamp(_device())
    columns = [(_label(r["device"], stamp), r) for r in runs]
    notes = [f"Load average (1 min) at the start and after each device: {', '.join(_f(x, '.1f') for x in load)} "
             f"on {stamp['cores']} cores (above about half the cores, other work shared the machine: the times "
             "are then not this machine's alone; the steps and the accuracy do not depend on it)."]
    base = json.loads(Path(baseline).read_text()) if baseline is not None else None
    if base is not None:
        bstamp = base.get("stamp", {})
        columns += [(f"{_label(r['device'], bstamp)} (stored, {bstamp.get('date', '?')[:10]})", r)
                    for r in base.get("devices", [])]
        bscan = base.get("scan") or {}
        same = all(bscan.get(k) == scan_meta.get(k) for k in ("views", "resolution", "scene", "arm_time_s"))
        notes.append(f"The stored columns are {baseline} (commit {bstamp.get('commit', '?')}), on "
                     + ("the same scan plan" if same else
                        f"another scan: {bscan.get('views', '?')} views at {bscan.get('resolution', '?')} of "
                        f"{bscan.get('scene', '?')}") + "." if base.get("devices") else
                     f"{baseline} holds no per-device results (an older format): no stored columns.")
    table = speed_table(scan_meta, columns)
    raw = {"scan": scan_meta, "devices": runs, "quick": quick, "load_average": load,
           "baseline": str(baseline) if baseline is not None else None}
    return write_report(out, "speed" + ("_quick" if quick else ""), "fitngp bench speed", stamp,
                        [("Stages", table + "\n\n" + "\n\n".join(notes))], raw)


def _load() -> float | None:
    """The 1-minute load average (None where the system has none)."""
    import os

    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def _label(device: str, stamp: dict) -> str:
    cpu = stamp.get("cpu", "?")
    if device.startswith("cuda"):
        name = str(stamp.get("device", ""))
        gpu = name[name.find("(") + 1:name.rfind(")")] if "(" in name else "GPU"
        return f"{device} ({gpu})"
    return f"cpu ({cpu}, {stamp.get('cores', '?')} cores)"


def fit_seconds(fit: dict) -> float:
    """The fit's own time from a ``fit_report.json``: its ``seconds`` is a dict of stages (bake,
    optimise, polish, spin, total) as the fitter writes it; a bare number is taken as the total."""
    secs = fit.get("seconds")
    if isinstance(secs, dict):
        return float(secs.get("total", float("nan")))
    return float(secs) if secs is not None else float("nan")


def fit_seconds_per_object(fit: dict) -> float:
    """The fit's time per fitted object (nan where it fitted none)."""
    n = int(fit.get("results") or 0)
    return fit_seconds(fit) / n if n else float("nan")


def _f(v: Any, fmt: str, none: str = "-") -> str:
    """``v`` formatted, or ``none`` where there is no number (nothing found: no median)."""
    return format(v, fmt) if isinstance(v, (int, float)) and math.isfinite(v) else none


def device_cells(r: dict, arm_time_s: float | None = None) -> dict[str, tuple[str, str]]:
    """One device's (time, what it reached) per row of the table, from :func:`time_stages`' result;
    ``arm_time_s``: the scan's planned arm time, for the whole job on a real cell."""
    s, fld, fit, tr, b = r["stages_s"], r["field"], r["fit"], r["truth"], r["budget"]
    locals_ = r.get("local_fields") or []
    local_txt = (f"; {len(locals_)} local fields, {min(x['steps'] for x in locals_)}–"
                 f"{max(x['steps'] for x in locals_)} of {b['local_steps']} steps" if locals_ else "")
    stopped = fld.get("stopped_by")
    field_txt = (f"{fld.get('steps')}/{b['max_steps']} steps"
                 + (f" (stopped by the {b['cap_s']:g} s cap)" if stopped == "time_cap" else "")
                 + f", PSNR {_f(fld.get('held_out_psnr'), '.2f')} dB" + local_txt)
    secs = fit.get("seconds")
    split = ", ".join(f"{k} {v:.1f}" for k, v in secs.items() if k != "total") if isinstance(secs, dict) else ""
    extra = ", ".join(f"{tr[k]} {name}" for k, name in (("wrong_model", "wrong model"), ("phantoms", "phantom"))
                      if tr.get(k))
    found = (f"{tr.get('found')}/{tr.get('objects')} found" + (f" (+{extra})" if extra else "")
             + f", median {_f(tr.get('median_translation_mm'), '.2f')} mm / {_f(tr.get('median_rotation_deg'), '.2f')}°"
             if tr.get("objects") is not None else f"{fit.get('results')} objects (no truth)")
    total = sum(float(s.get(k, 0.0)) for k in STAGES)
    job = total + float(arm_time_s) if isinstance(arm_time_s, (int, float)) else float("nan")
    return {
        "field": (f"{_f(s.get('field'), '.1f')} s", field_txt),
        "rays": (_f(fld.get("rays_per_s"), ".0f"),
                 f"{_f(fld.get('samples_per_s'), '.0f')} samples/s, {fld.get('samples_per_ray')} per ray"),
        "propose": (f"{_f(s.get('propose'), '.1f')} s", f"{fit.get('proposals')} clusters"),
        "fit": (f"{_f(s.get('fit'), '.1f')} s",
                f"{found}; {_f(fit_seconds_per_object(fit), '.1f')} s/object" + (f" ({split} s)" if split else "")),
        "total": (f"{total:.1f} s", f"{found}, pair {_f(tr.get('pairs_median_mm'), '.2f')} mm / "
                                    f"{_f(tr.get('pairs_median_deg'), '.2f')}°"),
        "job": (f"{_f(job, '.1f')} s", "planned arm time + field + proposals + fit"),
    }


ROWS = (("field", "field: training (step budget)"), ("rays", "field: rays/s (global field)"),
        ("propose", "proposals"), ("fit", "fit (all objects, one batch) + report"),
        ("total", "field + proposals + fit"), ("job", "whole job on a real cell"))


def speed_table(scan: dict, columns: list[tuple[str, dict]]) -> str:
    """The table of ``fitngp bench speed``: the scan's two rows, then one row per stage with a
    time and a "reached" column per device (``columns``: (label, :func:`time_stages` result))."""
    headers = ["stage"]
    for label, _ in columns:
        headers += [label, "reached"]
    w, h = scan.get("resolution") or ("?", "?")
    where = "stored scan" if scan.get("stored") else "this run"
    made = (scan.get("made_on") or {}).get("cpu", "?")
    blank = ["", ""] * (len(columns) - 1)
    rows = [["scan: arm time (trajectories + settle + capture, planned)", f"{_f(scan.get('arm_time_s'), '.1f')} s",
             f"{scan.get('views', '?')} views", *blank],
            ["scan: wall time in sim (incl. rendering)", f"{_f(scan.get('scan_wall_s'), '.1f')} s",
             f"{w}×{h}, 3×3 AA, on {made} ({where})", *blank]]
    cells = [device_cells(r, scan.get("arm_time_s")) for _, r in columns]
    for key, title in ROWS:
        row = [title]
        for c in cells:
            row += list(c[key])
        rows.append(row)
    return markdown_table(headers, rows)
