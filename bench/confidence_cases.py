"""Fit results with truth for the confidence's calibration: the M8 protocol's reduced scans.

Runs cases of ``fitngp bench paper`` (the same ``run_case``: a subset of a 78-view scan → field →
proposals → fit through the cell's stages) with a step budget, and stores each run folder's
per-object confidence features and errors in ``OUT/cases/KEY.json``. Resumes (rerun the command).

    .venv/bin/python bench/confidence_cases.py OUT --config config/sim.yaml \
        --cases m8_1:views10:0 m8_1:cov30:0 ...
    .venv/bin/python bench/rescan_bench.py OUT/work/m8_1-views10-s0 ...     # rescans on and off
    .venv/bin/python bench/confidence_calibrate.py docs/bench/rescan/rescan.json ...   # weights, reliability

Each scene is scanned once (78 views, ``OUT/work/scan_SCENE``, as ``fitngp bench paper`` does) unless
that folder is there already.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def objects_of(root: Path) -> list[dict]:
    """Per object of a finished run: its confidence features, confidence and error (None: phantom)."""
    poses = json.loads((root / "poses.json").read_text())["objects"]
    rep = json.loads((root / "fit_report.json").read_text())
    truth = rep.get("truth", {})
    out = [{"name": o["name"], "model": o["model"], "confidence": o.get("confidence"),
            "features": o.get("confidence_features"), "fitness": o["fitness"], "margin": o["margin"],
            "spin_observable": o.get("spin_observable"), "error": o.get("error")} for o in poses]
    return [{**o, "missed_in_scene": truth.get("missed", [])} for o in out]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("out", type=Path)
    ap.add_argument("--config", default="config/demo.yaml")
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--local-steps", type=int, default=60)
    ap.add_argument("--cases", nargs="+", required=True, help="SCENE:KIND:SEED, KIND views10, cov30, all, ...")
    a = ap.parse_args(argv)
    from fitngp.bench.paper import (
        Protocol,
        camera_directions,
        coverage_views,
        random_views,
        run_case,
        scan_scene,
        view_indices,
    )
    from fitngp.config import load_config

    cfg = load_config(a.config)
    proto = Protocol((), (), (), 1, budget_s=3600.0, width=640, height=480, curve_scene_count=0,
                     max_steps=a.steps, local_steps=a.local_steps)
    work = a.out / "work"
    (a.out / "cases").mkdir(parents=True, exist_ok=True)
    for spec in a.cases:
        scene, kind, seed = spec.split(":")
        key = f"{scene}-{kind}-s{seed}"
        dst = a.out / "cases" / f"{key}.json"
        if dst.is_file():
            continue
        scan_root = scan_scene(cfg, proto, scene, work)
        views = view_indices(scan_root / "scan")
        if kind == "all":
            keep = views
        elif kind.startswith("views"):
            keep = random_views(views, int(kind[5:]), int(seed))
        else:
            keep = coverage_views(views, camera_directions(scan_root / "scan"), float(kind[3:]), int(seed))
        res = run_case(cfg, proto, scene, scan_root, work, key, keep)
        res["per_object"] = objects_of(work / key)
        dst.write_text(json.dumps(res, indent=1))
        print(key, res["found"], "/", res["objects"], flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
