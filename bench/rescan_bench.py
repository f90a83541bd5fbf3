"""Rescans on and off, on simulated scenes scanned with a poor view set (docs/bench/rescan.md).

Each case is a finished run folder of a reduced scan (``bench/confidence_cases.py`` makes them:
the M8 protocol's 10-view or 30°-coverage subsets → field → proposals → fit through the cell's
stages). "Without" is the run as the fit stage left it, which is what a job with ``rescan.rounds:
0`` (the default) reports; "with" is a copy of it (``NAME-rescan``) on which the cell's own rescan
stage runs on the simulated cell of the same scene: next best views, capture, local field update,
refit. The table compares found, within 5 mm / 5°, views added, and the errors of the objects that
were confident before (they get no views and must not get worse).

    .venv/bin/python bench/rescan_bench.py OUT/work/m8_1-views10-s0 ... --config config/nbv_cal.yaml \
        --rounds 1 --out docs/bench/rescan.md
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path


def _objects(run: Path) -> tuple[list[dict], dict]:
    poses = json.loads((run / "poses.json").read_text())
    rep = json.loads((run / "fit_report.json").read_text())
    return poses["objects"], rep.get("truth", {})


def _within(o: dict) -> bool:
    e = o.get("error")
    return e is not None and e["translation_mm"] <= 5 and e["rotation_deg"] <= 5


def summarise(objs: list[dict], truth: dict) -> dict:
    n = truth.get("objects", 0)
    return {"objects": n, "found": truth.get("found", 0), "within": sum(_within(o) for o in objs),
            "phantoms": truth.get("phantoms", 0) + truth.get("wrong_model", 0), "results": len(objs)}


def rescan_case(src: Path, config, rounds: int) -> tuple[Path, float]:
    """Copy ``src`` to ``src-rescan`` and run the cell's rescan stage on it (sim, the case's scene)."""
    from fitngp.bench.paper import _run_stages
    from fitngp.cell.cell import Cell
    from fitngp.cell.machine import Stage
    from fitngp.cell.runs import RunFolder
    from fitngp.options import with_overrides

    dst = src.with_name(src.name + "-rescan")
    if dst.is_dir() and RunFolder.open(dst).is_done(Stage.RESCAN) and (dst / "rescan" / "state.json").is_file():
        return dst, json.loads((dst / "rescan" / "state.json").read_text()).get("elapsed_s", 0.0)
    if not (dst / "rescan" / "state.json").is_file():  # else an interrupted rescan: the stage resumes it
        if dst.exists():
            shutil.rmtree(dst)
        shutil.copytree(src, dst, ignore=shutil.ignore_patterns(".fitngp.lock"))
    scene = json.loads((src / "scan" / "truth.json").read_text())["scene"]
    scene = scene.get("name", scene) if isinstance(scene, dict) else scene
    cfg = with_overrides(config, rescan={"rounds": rounds})
    run = RunFolder.open(dst)
    cell = Cell.from_config(cfg, sim=True, scene=scene, runs_dir=dst.parent)
    try:
        cell.connect()
        _run_stages(cell, run, (Stage.RESCAN,))
    finally:
        cell.close()
    # the stage's own clock: every interrupted attempt included
    return dst, float(json.loads((dst / "rescan" / "state.json").read_text()).get("elapsed_s", 0.0))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", type=Path, nargs="+", help="finished run folders of reduced scans")
    ap.add_argument("--config", default="config/sim.yaml")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None, help="markdown table to write")
    a = ap.parse_args(argv)
    from fitngp.config import load_config

    config = load_config(a.config)
    rows = ["| case | objects | found off → on | within 5 mm / 5° off → on | phantoms off → on | views added | "
            "confident before: views, worst change mm / ° | rescan s |",
            "| --- | ---: | ---: | ---: | ---: | ---: | --- | ---: |"]
    data = []
    for src in a.runs:
        off, truth_off = _objects(src)
        dst, secs = rescan_case(src, config, a.rounds)
        on, truth_on = _objects(dst)
        doc = json.loads((dst / "poses.json").read_text())
        added = doc.get("rescan", {}).get("views_added", 0)
        s0, s1 = summarise(off, truth_off), summarise(on, truth_on)
        thr = config.rescan.confidence_threshold
        # confident before = as the rescan judged them (its own reading of the fit's confidence)
        sure = [p for p in on if (p.get("rescan", {}).get("confidence_before") or 0) >= thr]
        worst_t = worst_r = 0.0
        views_sure = 0
        for p in sure:
            views_sure += p["rescan"]["views_added"]
            b, e = p["rescan"].get("error_before"), p.get("error")
            if b and e:
                worst_t = max(worst_t, e["translation_mm"] - b["translation_mm"])
                worst_r = max(worst_r, e["rotation_deg"] - b["rotation_deg"])
        rows.append(f"| {src.name} | {s0['objects']} | {s0['found']} → {s1['found']} | {s0['within']} → "
                    f"{s1['within']} | {s0['phantoms']} → {s1['phantoms']} | {added} | {len(sure)} objects: "
                    f"{views_sure} views, {worst_t:+.2f} / {worst_r:+.2f} | {secs:.0f} |")
        data.append({"case": src.name, "off": s0, "on": s1, "views_added": added,
                     "per_object_on": on, "per_object_off": off})
    text = "\n".join(rows)
    print(text)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.with_suffix(".json").write_text(json.dumps(data, indent=1))
        a.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
