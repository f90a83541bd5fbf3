"""The fit again on the realistic suite's stored runs, with fit overrides, scored as the suite scores.

    .venv/bin/python bench/refit_realistic.py --runs runs/bench_realistic/runs/r1_fasteners ... \\
        [--set fit.KEY=VALUE ...] [--propose] --out OUT

Each RUN is a scene's run folder under the suite's work folder (``field/``, ``proposals.json``,
``scan/`` with ``truth.json``). The fit runs on the stored field and proposals with the run's own
config and the overrides (``--propose``: the proposals are made again on the stored field, with
the overrides: for a change to the proposal stage; :func:`fitngp.bench.fit_runs.refit_run` does
the same, but scores with the fit's own matching); its poses.json goes to ``OUT/<run>/`` and is scored by
:func:`fitngp.bench.realistic.score_realistic`, so the counts compare with the suite's table. Prints
found / within 5 mm / 5° / wrong model / phantoms per run and in all.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="+", required=True)
    ap.add_argument("--set", action="append", default=[], metavar="fit.KEY=VALUE")
    ap.add_argument("--propose", action="store_true", help="make the proposals again on the stored field")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    import torch
    import yaml

    from fitngp.bench.realistic import score_realistic
    from fitngp.config import load_config, with_overrides
    from fitngp.dataset import load_dataset
    from fitngp.fitting.catalogue import load_catalogue
    from fitngp.fitting.field import load_field
    from fitngp.fitting.results import write_poses_json
    from fitngp.fitting.spin_views import PosedViews
    from fitngp.fitting.workflow import fit, proposals_from_json, propose

    fit_sets = {}
    for kv in a.set:
        key, _, value = kv.partition("=")
        section, _, name = key.partition(".")
        if section != "fit" or not name:
            ap.error(f"--set {kv}: expected fit.KEY=VALUE")
        fit_sets[name] = yaml.safe_load(value)
    total = {"found": 0, "objects": 0, "within": 0, "wrong_model": 0, "phantoms": 0}
    for run in map(Path, a.runs):
        cfg = load_config(run / "config.yaml")
        if fit_sets:
            cfg = with_overrides(cfg, fit=fit_sets)
        fc = cfg.fit
        field = load_field(run / "field", device=cfg.field.device)
        doc = json.loads((run / "proposals.json").read_text(encoding="utf-8"))
        catalogue = load_catalogue(cfg.resolve(cfg.objects.catalogue), fc.surface_points, fc.seed)
        views = (PosedViews.from_dataset(load_dataset(run / "scan"), getattr(field, "refined_poses", None))
                 if fc.spin_views else None)
        t0 = time.perf_counter()
        props = (propose(field, fc, cfg.scan.centre, cfg.cell.table_z).proposals if a.propose
                 else proposals_from_json(doc["proposals"]))
        with torch.no_grad():
            results, report = fit(field, catalogue, props, fc, doc.get("table_z"), views=views)
        out = Path(a.out) / run.name
        out.mkdir(parents=True, exist_ok=True)
        for sub in ("scan", "field"):
            if not (out / sub).exists():
                os.symlink((run / sub).resolve(), out / sub)
        write_poses_json(out / "poses.json", results, {m.name: m for m in catalogue.models})
        keys = ("proposals", "fallback", "hypotheses", "seconds", "model_from_views", "flip_from_views", "settled",
                "spin_views", "spin_deg", "split", "residual", "unexplained")
        (out / "fit_report.json").write_text(json.dumps({k: report.get(k) for k in keys}, default=str))
        sc = score_realistic(out, load_catalogue(cfg.resolve(cfg.objects.catalogue), n_points=256))
        within = sum(1 for r in sc["per_object"]
                     if r["found"] and r["translation_mm"] <= 5 and r["rotation_deg"] <= 5)
        print(f"{run.name}: {time.perf_counter() - t0:.0f} s, found {sc['found']}/{sc['objects']}, within {within}, "
              f"wrong model {sc['wrong_model']}, phantoms {sc['phantoms']}", flush=True)
        for k in ("found", "objects", "wrong_model", "phantoms"):
            total[k] += sc[k]
        total["within"] += within
    print(f"all: found {total['found']}/{total['objects']}, within {total['within']}, "
          f"wrong model {total['wrong_model']}, phantoms {total['phantoms']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
