"""``fitngp fit DATASET --objects OBJECTS.yaml --out DIR [--field DIR] [--truth TRUTH.json]``.

Loads (or trains) the radiance field, then runs the fit's workflow
(:mod:`fitngp.fitting.workflow`, the same the cell's stages run): proposes object locations
from its density above the table plane, fits every catalogue model at every proposal in one
batch, and writes ``poses.json``, ``poses_bop.csv`` (BOP results in the reference view's camera
frame), ``fit_report.json`` and overlay PNGs into DIR. With ``--truth`` it prints the
symmetry-aware errors of every object and the paper's median relative error over all object pairs.
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from fitngp.cli import out_folder
from fitngp.config import load_config
from fitngp.dataset import load_dataset
from fitngp.errors import InputError
from fitngp.fitting.catalogue import load_catalogue
from fitngp.fitting.field import load_field, train_field
from fitngp.fitting.field.data import scan_centre
from fitngp.fitting.overlay import write_overlays
from fitngp.fitting.results import load_truth, write_bop_csv, write_poses_json
from fitngp.fitting.spin_views import PosedViews
from fitngp.fitting.workflow import fit, overlay_views, propose, reference_view, score, why_nothing_found
from fitngp.io import atomic_write_json


def dataset_table_z(dataset, cfg) -> float:
    """The table plane of a dataset: its own (``transforms.json``'s ``fitngp.table_z``, written by
    the cell) when it says, else the configuration's (``field.table_z``, else ``cell.table_z``)."""
    z = dataset.meta.get("table_z")
    if isinstance(z, (int, float)) and np.isfinite(z):
        return float(z)
    return float(cfg.field.table_z if cfg.field.table_z != 0.0 else cfg.cell.table_z)


def look_centre(field, dataset, table_z: float) -> list[float]:
    """Where to search for objects: the centre of the field's box (a trained field's box is
    around the point the cameras look at), else that point from the dataset's camera poses —
    never the cell configuration's scan centre, which a dataset from elsewhere knows nothing of."""
    box = getattr(field, "box", None)
    if box is not None:
        c = 0.5 * (np.asarray(box[0], float) + np.asarray(box[1], float))
        c[2] = table_z
        return c.tolist()
    return scan_centre(dataset.poses(), table_z).tolist()


def _field(args, cfg, dataset, out: Path):
    """The density field: loaded from --field, or trained into OUT/field (progress on stderr)."""

    if args.field:
        print(f"field: loading {args.field}", file=sys.stderr)
        return load_field(args.field)
    fcfg = replace(cfg.field, table_z=dataset_table_z(dataset, cfg))
    if args.budget is not None:
        fcfg = replace(fcfg, budget_s=float(args.budget))
    if getattr(args, "steps", None) is not None:
        fcfg = replace(fcfg, max_steps=int(args.steps))
    print(f"field: training on {len(dataset)} views ({fcfg.max_steps} steps, cap {fcfg.budget_s:.0f} s) "
          f"into {out / 'field'}", file=sys.stderr)

    def progress(e) -> None:
        ps = f"{e.psnr:5.2f} dB" if e.psnr is not None else "   -    "
        of = fcfg.max_steps if e.phase == "global" else fcfg.local_steps
        print(f"\rfield: {e.phase:8s} step {e.step:5d}/{of}  PSNR {ps}  occupied "
              f"{100 * e.occupied:5.1f}%  [{e.elapsed:5.0f} s]", end="", file=sys.stderr, flush=True)

    field, _ = train_field(dataset, fcfg, out / "field", progress=progress)
    print(file=sys.stderr)
    return field


def cmd_fit(args) -> int:
    cfg = load_config(args.config)
    fc = cfg.fit
    dataset = load_dataset(args.dataset)
    cat_path = Path(args.objects) if args.objects else cfg.resolve(cfg.objects.catalogue)
    if not cat_path.is_file():
        raise InputError(f"{cat_path}: object catalogue not found (--objects or objects.catalogue)")
    catalogue = load_catalogue(cat_path, fc.surface_points, fc.seed)
    out = out_folder(args.out)
    models = {m.name: m for m in catalogue.models}
    truth = load_truth(args.truth) if args.truth else None
    t0 = time.perf_counter()
    field = _field(args, cfg, dataset, out)
    t_field = time.perf_counter() - t0

    def progress(stage: str, frac: float) -> None:
        print(f"\r{stage}: {100 * frac:5.1f}%", end="", file=sys.stderr, flush=True)

    table_z = dataset_table_z(dataset, cfg)
    found = propose(field, fc, look_centre(field, dataset, table_z), table_z)
    print(f"proposals: {len(found.proposals)} clusters above the table at z = {found.table_z * 1000:.1f} mm"
          f"{found.ignored()}", file=sys.stderr)
    if not found.proposals:
        print(why_nothing_found(field, fc, found), file=sys.stderr)
    views = PosedViews.from_dataset(dataset, getattr(field, "refined_poses", None)) if fc.spin_views else None
    results, report = fit(field, catalogue, found.proposals, fc, found.table_z, views=views, progress=progress)
    print(file=sys.stderr)
    report.update({"field_s": t_field, "table_z": found.table_z, "search_box": [found.lo.tolist(), found.hi.tolist()],
                   "clusters": [p.to_json() for p in found.proposals], "specks": len(found.specks),
                   "floating": len(found.floating)})

    if truth is not None:
        score(results, truth[0], report, models)
    out.mkdir(parents=True, exist_ok=True)
    write_poses_json(out / "poses.json", results, {m.name: m for m in catalogue.models})
    ref = reference_view(dataset)
    write_bop_csv(out / "poses_bop.csv", results, dataset.frames[ref].base_T_cam, im_id=ref,
                  seconds=report["seconds"].get("total", -1.0))
    if fc.overlay_views > 0 and results:
        report["overlays"] = [str(p) for p in write_overlays(out, dataset, results, models,
                                                             overlay_views(dataset, fc.overlay_views))]
    atomic_write_json(out / "fit_report.json", report)

    print(f"{'name':24s} {'model':20s} {'fitness':>7s} {'margin':>7s}  position (mm)" +
          ("   error mm / deg" if truth else ""))
    for r in results:
        p = r.position * 1000
        err = f"   {r.error['translation_mm']:.2f} / {r.error['rotation_deg']:.2f}" if r.error else ""
        print(f"{r.name:24s} {r.model:20s} {r.fitness:7.3f} {r.margin:7.3f}  "
              f"{p[0]:7.1f} {p[1]:7.1f} {p[2]:6.1f}{err}"
              + ("   spin not observable" if r.spin_observable is False else ""))
    for u in report.get("unexplained", []):
        why = u.get("why") or f"best: {u['best_model']}, fitness {u['best_fitness']:.3f} < {fc.min_fitness}"
        print(f"unexplained cluster at {np.round(np.array(u['centre_m']) * 1000, 1).tolist()} mm ({why})")
    if truth is not None:
        s = report["truth"]
        print(f"truth: {s['found']}/{s['objects']} found, {s['wrong_model']} wrong model, "
              f"{s['phantoms']} phantoms; median {s['median_translation_mm']:.2f} mm / "
              f"{s['median_rotation_deg']:.2f} deg, worst {s['max_translation_mm']:.2f} mm / "
              f"{s['max_rotation_deg']:.2f} deg; pairs median {s['pairs_median_mm']:.2f} mm / "
              f"{s['pairs_median_deg']:.2f} deg")
    print(f"wrote {out / 'poses.json'} ({len(results)} objects, fit {report['seconds'].get('total', 0):.1f} s)",
          file=sys.stderr)
    return 0
