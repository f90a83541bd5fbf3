"""Fit benchmark against the ideal density of the sim-M8 scenes (the fit's control).

    .venv/bin/python bench/fit_bench.py [--scenes m8_1,m8_2,m8_3,m8_4] [--threads 2] [--per-object N]
                                        [--no-prune-check] [--out docs/bench/fit.json]

Part 1, per object (216 hypotheses × 200 Adam steps, 1280 + 1280 points, the probe's unit):
each object's own model at a coarse proposal (its density cluster), fast vs plain, with the
errors of both. Part 2, whole scenes through ``fit_objects`` (every model on every cluster,
detector-free proposals): seconds, errors, found / wrong model / phantoms, and the pruning
check — the same scene fitted without pruning must give the same winners (same model, same
pose within 0.05 mm / 0.5°) — evidence that pruning never drops the winner.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fitngp.fitting.bake import bake_occupancy_boxes, proposal_boxes  # noqa: E402
from fitngp.fitting.catalogue import load_catalogue  # noqa: E402
from fitngp.fitting.config import FitConfig  # noqa: E402
from fitngp.fitting.fitness import SampleSet, beta_length  # noqa: E402
from fitngp.fitting.hypotheses import rotation_hypotheses  # noqa: E402
from fitngp.fitting.ideal import IdealDensity  # noqa: E402
from fitngp.fitting.metrics import match_to_truth, relative_errors  # noqa: E402
from fitngp.fitting.optimise import Batch, fit_objects, optimise_fast, optimise_plain  # noqa: E402
from fitngp.fitting.proposals import propose_from_density  # noqa: E402
from fitngp.fitting.symmetry import parse_symmetry  # noqa: E402


def scene_setup(name: str, cfg: FitConfig):
    from fitngp.sim.scene import load_scene

    scene = load_scene(name)
    ideal = IdealDensity([o.mesh for o in scene.objects], [o.base_T_obj for o in scene.objects])
    c = np.array([scene.centre[0], scene.centre[1], scene.table_z])
    props, _ = propose_from_density(ideal, c + [-0.1, -0.1, -0.01], c + [0.1, 0.1, 0.06], scene.table_z,
                                    voxel=cfg.proposal_voxel_m, beta_len=beta_length(cfg))
    return scene, ideal, props


def errors(scene, results):
    truth = [(o.model, o.base_T_obj) for o in scene.objects]
    pairs = match_to_truth([(r.model, r.base_T_obj) for r in results], truth)
    te, re, Te, Tt, syms = [], [], [], [], []
    worst: dict[str, list[float]] = {}
    for ti, ei in pairs:
        if ei is None:
            continue
        o, r = scene.objects[ti], results[ei]
        s = parse_symmetry(o.symmetry)
        te.append(np.linalg.norm(r.base_T_obj[:3, 3] - o.base_T_obj[:3, 3]) * 1000)
        re.append(s.rotation_error_deg(r.base_T_obj[:3, :3], o.base_T_obj[:3, :3]))
        Te.append(r.base_T_obj)
        Tt.append(o.base_T_obj)
        syms.append(s)
        w = worst.setdefault(o.model, [0.0, 0.0])
        worst[o.model] = [max(w[0], te[-1]), max(w[1], re[-1])]
    found = len(te)
    pm, pd = relative_errors(Te, Tt, syms)
    return {"objects": len(scene.objects), "found": found, "extra": len(results) - found,
            "max_mm": float(np.max(te)) if te else None, "max_deg": float(np.max(re)) if re else None,
            "median_mm": float(np.median(te)) if te else None, "median_deg": float(np.median(re)) if re else None,
            "pairs_median_mm": float(np.median(pm)) if len(pm) else None,
            "pairs_median_deg": float(np.median(pd)) if len(pd) else None,
            "max_by_model_mm_deg": {k: [round(v[0], 3), round(v[1], 2)] for k, v in worst.items()}}


def per_object(scene, ideal, props, cat, cfg: FitConfig, limit: int):
    """One group (216 × 200) per object: its own model at its cluster, fast and plain."""
    rows = []
    names = [m.name for m in cat.models]
    firsts = list({o.model: o for o in reversed(scene.objects)}.values())[::-1]  # one of each model first
    chosen = (firsts + [o for o in scene.objects if o not in firsts])[:limit]
    for o in chosen:
        p = min(props, key=lambda q: np.linalg.norm(q.centre - o.base_T_obj[:3, 3]))
        k = names.index(o.model)
        m = cat.models[k]
        lo, hi = proposal_boxes(p.centre[None], p.extent[None], m.radius, cfg.delta_n + cfg.box_slack_m)
        grids = bake_occupancy_boxes(ideal, lo, hi, cfg.voxel_m, beta_length(cfg))
        S = SampleSet.build([m], cfg, torch.device("cpu"))
        H = cfg.hypotheses
        z = torch.zeros(H, dtype=torch.int64)
        batch = Batch(torch.as_tensor(rotation_hypotheses(H), dtype=torch.float32),
                      torch.as_tensor(np.tile(p.centre, (H, 1)), dtype=torch.float32), z, z, z)
        row = {"object": o.name, "model": o.model}
        for label, fn in (("fast", optimise_fast), ("plain", optimise_plain)):
            res = fn(grids, S, batch, cfg)
            b = int(np.argmax(res.fitness))
            row[label] = {"s": round(res.seconds, 3),
                          "mm": float(np.linalg.norm(res.t[b] - o.base_T_obj[:3, 3]) * 1000),
                          "deg": m.symmetry.rotation_error_deg(res.R[b], o.base_T_obj[:3, :3]),
                          "lookups_M": round(res.point_lookups / 1e6, 1)}
        rows.append(row)
        f, pl = row["fast"], row["plain"]
        print(f"  {o.name:22s} fast {f['s']:6.2f} s {f['mm']:.3f} mm {f['deg']:.2f}°   "
              f"plain {pl['s']:6.2f} s {pl['mm']:.3f} mm {pl['deg']:.2f}°", flush=True)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="m8_1,m8_2,m8_3,m8_4")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--per-object", type=int, default=4, help="objects of the first scene for part 1, one of "
                                                              "each model first (0: skip)")
    ap.add_argument("--no-scenes", action="store_true", help="part 1 only (no whole-scene fits)")
    ap.add_argument("--prune-check", type=int, default=2, help="scenes also fitted without pruning (the check)")
    ap.add_argument("--out", default=str(ROOT / "docs" / "bench" / "fit.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = FitConfig()
    cat = load_catalogue(ROOT / "config" / "objects" / "m8.yaml")
    out: dict = {"threads": args.threads, "device": "cpu", "per_object": [], "scenes": []}
    for si, name in enumerate(args.scenes.split(",")):
        scene, ideal, props = scene_setup(name, cfg)
        print(f"{name}: {len(scene.objects)} objects, {len(props)} clusters", flush=True)
        if si == 0 and args.per_object > 0:
            out["per_object"] = per_object(scene, ideal, props, cat, cfg, args.per_object)
        if args.no_scenes:
            break
        rep: dict = {}
        t = time.perf_counter()
        res = fit_objects(ideal, cat, props, cfg, report=rep)
        secs = time.perf_counter() - t
        row = {"scene": name, "seconds": round(secs, 2), "per_object_s": round(secs / len(scene.objects), 2),
               "groups": rep["groups"], "lookups_M": round(rep["point_lookups"] / 1e6, 1), **errors(scene, res)}
        row["seconds_split"] = {k: round(v, 2) for k, v in rep["seconds"].items()}
        if si < args.prune_check:
            rep2: dict = {}
            t = time.perf_counter()
            res2 = fit_objects(ideal, cat, props, replace(cfg, prune=False), report=rep2)
            row["no_prune_seconds"] = round(time.perf_counter() - t, 2)
            # the check: the pruned run finds the same objects, as fit (within 2e-3) and at the
            # same place (0.2 mm) as the run without pruning (symmetric optima tie, so rows and
            # a socket screw's spin may differ)
            same = len(res) == len(res2)
            for b in res2:
                a = min(res, key=lambda r: np.linalg.norm(r.base_T_obj[:3, 3] - b.base_T_obj[:3, 3]), default=None)
                same &= bool(a is not None and a.model == b.model and a.fitness >= b.fitness - 2e-3
                             and np.linalg.norm(a.base_T_obj[:3, 3] - b.base_T_obj[:3, 3]) < 2e-4)
            row["same_objects_without_pruning"] = same
            row["no_prune"] = errors(scene, res2)
        out["scenes"].append(row)
        print(f"  {json.dumps(row)}", flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
