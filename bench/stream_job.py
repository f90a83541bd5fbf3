"""The whole job with the arm at the real arm's pace, the field trained after the scan or during it.

    .venv/bin/python bench/stream_job.py [--config config/demo.yaml] [--modes after,stream] [--set K=V]

Runs ``fitngp run --headless --sim`` with ``sim.realtime: true`` (the simulated arm sleeps so that
its moves take the planned time, as a UR5e's would) once per mode: ``after`` (``field.stream:
false``, the default: the field starts once the scan is done) and ``stream`` (``field.stream:
true``: it starts on the first views and takes each new one as it lands). For each it prints the
job's wall time from the first captured view to ``poses.json`` (image and file times on disk),
the scan's own span, the planned arm time, the field's steps and PSNR and the fit against the
truth (found, within 5 mm / 5°, medians). The issue's aim: first view to poses.json within the
arm time + 60 s at the same accuracy. Modes run one after the other, in the same conditions.
Needs the integrator's calibration first (``make demo`` runs it).

``--replay``: a first, untimed job renders the scan's images into a render cache
(``sim.render_cache``), and every timed mode reads them back instead of rendering: the simulated
camera then costs the CPU what a real camera's frames do (almost nothing), as on a real cell. The
images, poses and results are the same as rendered ones (the cache is keyed by the true pose and
the noise seed). Without it the simulated camera's renders share the cores with the trainer.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _config(base: str, work: Path, mode: str, sets: list[str], cache: Path | None = None) -> Path:
    cfg = work / f"{mode}.yaml"
    cached = [f"  render_cache: {cache}"] if cache is not None else []
    by: dict[str, list[str]]
    if mode == "fill":   # the untimed job that renders the images: the scan at full speed, no field to speak of
        by = {"sim": ["  realtime: false", *cached], "field": ["  max_steps: 2", "  local_steps: 1"]}
    else:
        stream = "true" if mode == "stream" else "false"
        by = {"sim": ["  realtime: true", *cached], "field": [f"  stream: {stream}"]}
    for kv in sets:
        key, _, value = kv.partition("=")
        section, _, name = key.partition(".")
        by.setdefault(section, []).append(f"  {name}: {value}")
    lines = [f"extends: {Path(base).resolve()}"] + [x for s, items in by.items() for x in (f"{s}:", *items)]
    cfg.write_text("\n".join(lines) + "\n")
    return cfg


def measure(run: Path) -> dict:
    """Times and results of a finished run folder."""
    images = sorted((run / "scan" / "images").glob("*"), key=lambda p: p.stat().st_mtime)
    poses_p = run / "poses.json"
    out: dict = {"run": f"{run.parent.name}/{run.name}", "views": len(images)}  # mode/run: the work folder is temporary
    if images:
        out["scan_span_s"] = round(images[-1].stat().st_mtime - images[0].stat().st_mtime, 1)
    if images and poses_p.is_file():
        out["first_view_to_poses_s"] = round(poses_p.stat().st_mtime - images[0].stat().st_mtime, 1)
    rep_p = run / "field" / "report.json"
    if rep_p.is_file():
        rep = json.loads(rep_p.read_text())
        out["field"] = {k: rep.get(k) for k in ("steps", "held_out_psnr", "elapsed_s", "stopped_by")}
        out["field"]["stream"] = rep.get("stream")
    if poses_p.is_file():
        objs = json.loads(poses_p.read_text())["objects"]
        errs = [o["error"] for o in objs if o.get("error")]
        out["objects"] = len(objs)
        out["within_5mm_5deg"] = sum(1 for e in errs if e["translation_mm"] <= 5 and e["rotation_deg"] <= 5)
        if errs:
            import numpy as np

            out["median_mm"] = round(float(np.median([e["translation_mm"] for e in errs])), 3)
            out["median_deg"] = round(float(np.median([e["rotation_deg"] for e in errs])), 3)
    fit_p = run / "fit_report.json"
    if fit_p.is_file():
        fit = json.loads(fit_p.read_text())
        out["fit_seconds"] = fit.get("seconds")
        out["truth"] = {k: (fit.get("truth") or {}).get(k) for k in ("objects", "found", "wrong_model", "phantoms")}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "config" / "demo.yaml"))
    ap.add_argument("--modes", default="after,stream")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--out", help="write the results here as JSON")
    ap.add_argument("--replay", action="store_true",
                    help="render the scan once, untimed, and let every mode read the images back")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from fitngp.cell.scan import plan_scan
    from fitngp.config import load_config

    cfg0 = load_config(a.config)
    arm_s = float(plan_scan(cfg0, cfg0.arm.home).arm_time_s)
    work = Path(tempfile.mkdtemp(prefix="fitngp_stream_"))
    results = {"arm_time_s": round(arm_s, 1), "replay": a.replay, "modes": {}}
    cache = work / "renders" if a.replay else None
    if cache is not None:
        fill = _config(a.config, work, "fill", [], cache)
        # its exit code does not matter (two field steps may well fail the quality gates): only the images do
        subprocess.run([sys.executable, "-m", "fitngp.cli", "run", "--headless", "--sim", "--config", str(fill),
                        "--out", str(work / "fill")], capture_output=True, text=True)
        print(f"replay: {len(list(cache.glob('*.npy')))} images rendered into {cache}", flush=True)
    for mode in a.modes.split(","):
        cfg = _config(a.config, work, mode, a.set, cache)
        t0 = time.time()
        proc = subprocess.run([sys.executable, "-m", "fitngp.cli", "run", "--headless", "--sim", "--config", str(cfg),
                               "--out", str(work / mode)], capture_output=True, text=True)
        runs = sorted(p for p in (work / mode).glob("*") if (p / "run.json").is_file())
        if proc.returncode != 0 or not runs:
            print(proc.stdout[-3000:], proc.stderr[-3000:], sep="\n")
            print(f"{mode}: the job failed (exit {proc.returncode})")
            return 1
        m = measure(runs[-1])
        m["process_s"] = round(time.time() - t0, 1)
        results["modes"][mode] = m
        print(f"{mode}: first view → poses.json {m.get('first_view_to_poses_s')} s (arm time {arm_s:.1f} s, "
              f"scan span {m.get('scan_span_s')} s); field {m.get('field')}; {m.get('within_5mm_5deg')}/"
              f"{(m.get('truth') or {}).get('objects')} within 5 mm / 5°, median {m.get('median_mm')} mm / "
              f"{m.get('median_deg')}°", flush=True)
    if a.out:
        Path(a.out).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
