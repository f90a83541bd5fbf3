"""``fitngp bench fit --runs RUN [RUN ...]``: the fit again on trained run folders, stage by stage.

Each RUN is a finished run folder (``fitngp run``, a ``fitngp bench paper`` case under
``OUT/work/``, a ``fitngp bench speed`` device folder) with ``field/``, ``proposals.json`` and
``scan/`` (``truth.json`` in simulation). The field and the proposals are those on disk, so only
the fit runs (:func:`fitngp.fitting.workflow.fit`, with the captured views at the field's refined
poses, as the cell's fit stage has them): a change to the fit is measured on the fields it will
meet, in seconds. The table gives each stage's time (bake, optimise, polish, the spin from the
field, the spin from the views) in total and per fitted object, and the errors against the truth;
the last row pools the runs (found over all instances, medians over all matched objects, the
paper's pair error pooled over the runs' pairs).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fitngp.bench.store import machine_stamp, markdown_table, write_report

STAGE_KEYS = ("bake", "optimise", "polish", "clutter", "spin", "spin_views")
STAGE_NAMES = {"bake": "bake", "optimise": "optimise", "polish": "polish", "clutter": "clutter", "spin": "spin (field)",
               "spin_views": "spin (views)"}


def refit_run(config: Any, run: Path) -> dict[str, Any]:
    """Fit ``run``'s field at its proposals with ``config`` (the run's own config.yaml where
    ``config`` is None); the fit report with the truth's scores, and the wall time."""
    import torch

    from fitngp.config import load_config
    from fitngp.dataset import load_dataset
    from fitngp.errors import InputError
    from fitngp.fitting.catalogue import load_catalogue
    from fitngp.fitting.field import load_field
    from fitngp.fitting.results import load_truth
    from fitngp.fitting.spin_views import PosedViews
    from fitngp.fitting.workflow import fit, proposals_from_json, score

    run = Path(run)
    for need in ("field/field.pt", "proposals.json", "scan/transforms.json"):
        if not (run / need).is_file():
            raise InputError(f"--runs {run}: no {need} (a finished run folder has field/, proposals.json and scan/)")
    cfg = config if config is not None else load_config(run / "config.yaml")
    fc = cfg.fit
    field = load_field(run / "field", device=cfg.field.device)
    doc = json.loads((run / "proposals.json").read_text(encoding="utf-8"))
    catalogue = load_catalogue(cfg.resolve(cfg.objects.catalogue), fc.surface_points, fc.seed)
    dataset = load_dataset(run / "scan")
    views = PosedViews.from_dataset(dataset, getattr(field, "refined_poses", None)) if fc.spin_views else None
    t0 = time.perf_counter()
    with torch.no_grad():
        results, report = fit(field, catalogue, proposals_from_json(doc["proposals"]), fc, doc.get("table_z"),
                              views=views)
    report["wall_s"] = time.perf_counter() - t0
    truth_path = run / "scan" / "truth.json"
    if truth_path.is_file():
        score(results, load_truth(truth_path)[0], report, {m.name: m for m in catalogue.models})
    report["run"] = str(run)
    report["scene"] = str(getattr(getattr(cfg, "sim", None), "scene", "") or "")
    if (run / "config.yaml").is_file():   # the scene the run scanned (a --config may name another)
        report["scene"] = str(load_config(run / "config.yaml").sim.scene)
    report["objects_fitted"] = len(results)
    return report


def fit_runs_table(reports: list[dict[str, Any]]) -> str:
    """One row per run and a pooled row: seconds per stage (total, per object), errors."""
    import numpy as np

    headers = ["run", "objects", *(STAGE_NAMES[k] + " s" for k in STAGE_KEYS), "fit s", "s/object",
               "found", "median mm / °", "pair median mm / °"]
    rows = []

    def row(name: str, reps: list[dict[str, Any]]) -> list[Any]:
        n = sum(int(r.get("objects_fitted") or 0) for r in reps)
        secs = {k: sum(float(r["seconds"].get(k, 0.0)) for r in reps) for k in STAGE_KEYS}
        total = sum(float(r["seconds"].get("total", 0.0)) for r in reps)
        per = (lambda v: f"{v:.1f} ({v / n:.2f})") if n else (lambda v: f"{v:.1f}")
        tr = [r.get("truth") or {} for r in reps]
        errs = np.array([[o["translation_mm"], o["rotation_deg"]] for t in tr for o in t.get("per_object", [])
                         if o.get("found")]).reshape(-1, 2)
        pm = [x for t in tr for x in t.get("pairs_mm", [])]
        pd = [x for t in tr for x in t.get("pairs_deg", [])]
        found = (f"{sum(t.get('found', 0) for t in tr)}/{sum(t.get('objects', 0) for t in tr)}"
                 + "".join(f", {v} {what}" for what, v in (
                     ("wrong model", sum(t.get("wrong_model", 0) for t in tr)),
                     ("phantoms", sum(t.get("phantoms", 0) for t in tr))) if v)) if any(tr) else "-"
        med = (f"{np.median(errs[:, 0]):.2f} / {np.median(errs[:, 1]):.2f}" if len(errs) else "-")
        pair = f"{np.median(pm):.2f} / {np.median(pd):.2f}" if pm else "-"
        return [name, n, *(per(secs[k]) for k in STAGE_KEYS), f"{total:.1f}", f"{total / n:.2f}" if n else "-",
                found, med, pair]

    for r in reports:
        rows.append(row(f"{r.get('scene') or '?'} ({Path(r['run']).name})", [r]))
    if len(reports) > 1:
        rows.append(row("all", reports))
    return markdown_table(headers, rows)


def run_fit_runs(config: Any, runs: list[Path], out: Path, threads: int = 0,
                 log: Callable[[str], None] = print) -> Path:
    """Refit each of ``runs`` (:func:`refit_run`), print and write ``OUT/fit_runs.md`` / ``.json``."""
    import torch

    if threads > 0:
        torch.set_num_threads(threads)
    reports = []
    for run in runs:
        rep = refit_run(config, Path(run))
        reports.append(rep)
        s = rep["seconds"]
        log(f"{run}: {rep['objects_fitted']} objects in {s.get('total', 0):.1f} s ("
            + ", ".join(f"{STAGE_NAMES[k]} {s.get(k, 0):.1f}" for k in STAGE_KEYS) + ")")
    stamp = machine_stamp()
    table = fit_runs_table(reports)
    note = (f"torch threads: {torch.get_num_threads()}; each run's fit on its stored field and proposals "
            "(seconds in brackets: per fitted object).")
    slim = [{k: v for k, v in r.items() if k not in ("overlays",)} for r in reports]
    return write_report(Path(out), "fit_runs", "fitngp bench fit --runs", stamp,
                        [("Fit stage by stage", table + "\n\n" + note)], {"runs": slim})
