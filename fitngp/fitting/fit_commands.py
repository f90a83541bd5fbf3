"""``fitngp fit DATASET --objects OBJECTS.yaml --out DIR [--field DIR] [--truth TRUTH.json]``.

Loads (or trains) the radiance field, proposes object locations from its density above the
table plane, fits every catalogue model at every proposal in one batch, and writes
``poses.json``, ``poses_bop.csv`` (BOP results in the reference view's camera frame),
``fit_report.json`` and overlay PNGs into DIR. With ``--truth`` it prints the symmetry-aware
errors of every object and the paper's median relative error over all object pairs.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np


def _field(args, cfg, dataset, out: Path):
    """The density field: loaded from --field, or trained into OUT/field."""
    try:
        from fitngp.fitting.field import load_field, train_field
    except ImportError as e:  # the field package is built by another part of the project
        from fitngp.errors import JobFailed

        raise JobFailed(f"the radiance field package (fitngp.fitting.field) is not available ({e}); "
                        "fit needs it to load or train a field") from None
    if args.field:
        print(f"field: loading {args.field}", file=sys.stderr)
        return load_field(args.field)
    from dataclasses import replace

    fcfg = cfg.field if getattr(args, "budget", None) is None else replace(cfg.field, budget_s=float(args.budget))
    print(f"field: training on {len(dataset)} views ({fcfg.budget_s:.0f} s budget) into {out / 'field'}",
          file=sys.stderr)
    field, _ = train_field(dataset, fcfg, out / "field")
    return field


def search_box(field, cfg, table_z: float) -> tuple[np.ndarray, np.ndarray]:
    """Where to look for objects: around the scan centre, from the table up, inside the field's box."""
    fc = cfg.fit
    c = np.asarray(cfg.scan.centre, float)
    lo = np.array([c[0] - fc.search_half_xy_m, c[1] - fc.search_half_xy_m, table_z])
    hi = np.array([c[0] + fc.search_half_xy_m, c[1] + fc.search_half_xy_m, table_z + fc.search_height_m])
    box = getattr(field, "box", None)
    if box is not None:
        lo = np.maximum(lo, np.asarray(box[0], float))
        hi = np.minimum(hi, np.asarray(box[1], float))
    return lo, hi


def cmd_fit(args) -> int:
    import torch

    from fitngp.config import load_config
    from fitngp.dataset import load_dataset
    from fitngp.errors import InputError
    from fitngp.fitting.catalogue import load_catalogue
    from fitngp.fitting.fitness import beta_length
    from fitngp.fitting.optimise import fit_objects
    from fitngp.fitting.overlay import write_overlays
    from fitngp.fitting.proposals import estimate_table_z, propose_from_density
    from fitngp.fitting.results import load_truth, write_bop_csv, write_poses_json
    from fitngp.io import atomic_write_json

    cfg = load_config(args.config)
    fc = cfg.fit
    out = Path(args.out)
    dataset = load_dataset(args.dataset)
    cat_path = Path(args.objects) if args.objects else cfg.resolve(cfg.objects.catalogue)
    if not cat_path.is_file():
        raise InputError(f"{cat_path}: object catalogue not found (--objects or objects.catalogue)")
    catalogue = load_catalogue(cat_path, fc.surface_points, fc.seed)
    truth = load_truth(args.truth) if args.truth else None
    t0 = time.perf_counter()
    field = _field(args, cfg, dataset, out)
    t_field = time.perf_counter() - t0

    field_table = getattr(field, "table_z", None)  # fitngp fields know their table plane
    table_z = float(field_table) if field_table is not None else float(cfg.cell.table_z)
    if fc.table_from_density and field_table is None:
        c = np.asarray(cfg.scan.centre, float)
        est = estimate_table_z(field, [c[0] - 0.05, c[1] - 0.05, table_z - 0.02],
                               [c[0] + 0.05, c[1] + 0.05, table_z + 0.02], 0.0005, beta_length(fc))
        table_z = est if est is not None else table_z
    lo, hi = search_box(field, cfg, table_z)

    def progress(stage: str, frac: float) -> None:
        print(f"\r{stage}: {100 * frac:5.1f}%", end="", file=sys.stderr, flush=True)

    with torch.no_grad():
        props, small = propose_from_density(field, lo, hi, table_z, voxel=fc.proposal_voxel_m,
                                            beta_len=beta_length(fc), occupied=fc.proposal_occupancy,
                                            clearance=fc.table_clearance_m, min_volume_mm3=fc.min_cluster_mm3)
        print(f"proposals: {len(props)} clusters above the table at z = {table_z * 1000:.1f} mm "
              f"({len(small)} specks ignored)", file=sys.stderr)
        if not props:
            from fitngp.fitting.bake import bake_density

            sigma, _ = bake_density(field, lo + [0, 0, fc.table_clearance_m], hi, 0.002)
            need = -np.log(1 - fc.proposal_occupancy) / beta_length(fc)
            top = float(torch.quantile(sigma.flatten()[:: max(1, sigma.numel() // 1_000_000)], 0.999))
            print(f"no object found: the field's density above the table peaks at σ ≈ {top:.0f}/m (99.9th "
                  f"percentile), matter needs σ > {need:.0f}/m (occupancy {fc.proposal_occupancy} at "
                  f"β_len {beta_length(fc) * 1000:.1f} mm); the field is probably under-trained "
                  f"(see its report.json: steps, PSNR) — train longer (--budget) or lower "
                  f"fit.proposal_occupancy", file=sys.stderr)
        report: dict = {}
        views = None
        if fc.spin_views:
            from fitngp.fitting.spin_views import PosedViews

            views = PosedViews.from_dataset(dataset, getattr(field, "refined_poses", None))
        results = fit_objects(field, catalogue, props, fc, progress=progress, table_z=table_z, report=report,
                              views=views)
    print(file=sys.stderr)
    report.update({"field_s": t_field, "table_z": table_z, "search_box": [lo.tolist(), hi.tolist()],
                   "clusters": [p.to_json() for p in props], "specks": len(small)})

    if truth is not None:
        _score(results, truth[0], report, {m.name: m for m in catalogue.models})
    out.mkdir(parents=True, exist_ok=True)
    write_poses_json(out / "poses.json", results)
    ref = int(np.argmax([f.base_T_cam[2, 3] for f in dataset.frames]))  # the most top-down view
    write_bop_csv(out / "poses_bop.csv", results, dataset.frames[ref].base_T_cam, im_id=ref,
                  seconds=report["seconds"].get("total", -1.0))
    models = {m.name: m for m in catalogue.models}
    if fc.overlay_views > 0 and results:
        n = len(dataset)
        spread = [int(round(k)) for k in np.linspace(0, n - 1, min(fc.overlay_views, n))]
        views = sorted(dict.fromkeys([ref, *[v for v in spread if v != ref]]))[:fc.overlay_views]
        report["overlays"] = [str(p) for p in write_overlays(out, dataset, results, models, views)]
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


def _score(results: list, truth: list, report: dict, models: dict) -> None:
    """Attach errors to the matched results and summarise them in ``report["truth"]``."""
    from fitngp.fitting.metrics import add_s_mm, match_to_truth, mssd_mm, relative_errors

    est = [(r.model, r.base_T_obj) for r in results]
    tru = [(t.model, t.base_T_obj) for t in truth]
    pairs = match_to_truth(est, tru)
    te, re, Te, Tt, syms = [], [], [], [], []
    per = []
    for ti, ei in pairs:
        t = truth[ti]
        if ei is None:
            per.append({"truth": t.name, "model": t.model, "found": None})
            continue
        r = results[ei]
        a = float(np.linalg.norm(r.base_T_obj[:3, 3] - t.base_T_obj[:3, 3]) * 1000)
        b = t.symmetry.rotation_error_deg(r.base_T_obj[:3, :3], t.base_T_obj[:3, :3])
        r.error = {"translation_mm": round(a, 4), "rotation_deg": round(b, 4)}
        extra = {"add_s_mm": round(add_s_mm(models[r.model], r.base_T_obj, t.base_T_obj), 4),
                 "mssd_mm": round(mssd_mm(models[r.model], r.base_T_obj, t.base_T_obj), 4)}
        te.append(a)
        re.append(b)
        Te.append(r.base_T_obj)
        Tt.append(t.base_T_obj)
        syms.append(t.symmetry)
        per.append({"truth": t.name, "model": t.model, "found": r.name, **r.error, **extra})
    matched = {ei for _, ei in pairs if ei is not None}
    # a result at a truth object's place with the wrong model
    wrong = 0
    for k, r in enumerate(results):
        if k in matched:
            continue
        if any(np.linalg.norm(r.base_T_obj[:3, 3] - t.base_T_obj[:3, 3]) < 0.01 for t in truth):
            wrong += 1
    pm, pd = relative_errors(Te, Tt, syms)
    report["truth"] = {
        "objects": len(truth), "found": len(te), "wrong_model": wrong,
        "phantoms": len(results) - len(matched) - wrong,
        "median_translation_mm": float(np.median(te)) if te else float("nan"),
        "median_rotation_deg": float(np.median(re)) if re else float("nan"),
        "max_translation_mm": float(np.max(te)) if te else float("nan"),
        "max_rotation_deg": float(np.max(re)) if re else float("nan"),
        "pairs_median_mm": float(np.median(pm)) if len(pm) else float("nan"),
        "pairs_median_deg": float(np.median(pd)) if len(pd) else float("nan"),
        "per_object": per,
    }
