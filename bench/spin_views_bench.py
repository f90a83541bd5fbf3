"""The spin read from the captured views (fitting/spin_views.py), on finished runs with truth.

    .venv/bin/python bench/spin_views_bench.py RUN [RUN ...] [--perturb DEG] [--max-views 24,12]

Each RUN is a run folder (`fitngp run`, or a `fitngp bench paper` case under OUT/work/) with
scan/, field/ and poses.json. Every fitted object matched to the truth with the right model is
given to ``refine_spin_views`` from its poses.json pose (with ``--perturb``: turned about its
axis by ±DEG, alternately), with the other fitted objects as occluders. The script prints the
symmetry-aware rotation error before and after, per model and overall, and the seconds per
object, for each ``--max-views``.

To measure what the views add to a fit, give it runs fitted without them (`fit: {spin_views:
false}` in the config); runs fitted with them measure the recovery from ``--perturb``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fitngp.dataset import load_dataset  # noqa: E402
from fitngp.fitting.catalogue import load_catalogue  # noqa: E402
from fitngp.fitting.config import FitConfig  # noqa: E402
from fitngp.fitting.field import load_field  # noqa: E402
from fitngp.fitting.metrics import match_to_truth  # noqa: E402
from fitngp.fitting.results import load_truth  # noqa: E402
from fitngp.fitting.spin_views import PosedViews, refine_spin_views  # noqa: E402
from fitngp.fitting.symmetry import _rot_z  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--catalogue", type=Path, default=ROOT / "config" / "objects" / "m8.yaml")
    ap.add_argument("--perturb", type=float, default=0.0, help="turn each start about its axis by ±DEG")
    ap.add_argument("--max-views", default="24", help="comma-separated spin_views_max values to compare")
    args = ap.parse_args(argv)
    models = {m.name: m for m in load_catalogue(args.catalogue).models}
    cfgs = {n: replace(FitConfig(), spin_views_max=n) for n in map(int, args.max_views.split(","))}
    before: list[tuple[str, float]] = []
    after: dict[int, list[float]] = {n: [] for n in cfgs}
    seconds = {n: 0.0 for n in cfgs}
    k = 0
    for run in args.runs:
        truth, _ = load_truth(run / "scan" / "truth.json")
        est = [(o["model"], np.asarray(o["base_T_obj"], float))
               for o in json.loads((run / "poses.json").read_text())["objects"]]
        views = PosedViews.from_dataset(load_dataset(run / "scan"), load_field(run / "field").refined_poses)
        for ti, ei in match_to_truth(est, [(t.model, t.base_T_obj) for t in truth]):
            if ei is None or est[ei][0] != truth[ti].model:
                continue
            t, m = truth[ti], models[est[ei][0]]
            T = est[ei][1].copy()
            k += 1
            T[:3, :3] = T[:3, :3] @ _rot_z(np.radians(args.perturb if k % 2 else -args.perturb))
            others = [(models[name].mesh, To) for j, (name, To) in enumerate(est) if j != ei]
            before.append((t.model, t.symmetry.rotation_error_deg(T[:3, :3], t.base_T_obj[:3, :3])))
            for n, cfg in cfgs.items():
                t0 = time.perf_counter()
                T2, _, _ = refine_spin_views(views, m, T, cfg, others)
                seconds[n] += time.perf_counter() - t0
                after[n].append(t.symmetry.rotation_error_deg(T2[:3, :3], t.base_T_obj[:3, :3]))
    if not before:
        print("no fitted object matched the truth with the right model", file=sys.stderr)
        return 1
    kinds = sorted({name for name, _ in before})
    print("| model | n | start: median / max ° | " + " | ".join(f"{n} views: median / max °" for n in cfgs) + " |")
    print("| --- | --- | --- | " + " | ".join("---" for _ in cfgs) + " |")
    for kind in [*kinds, "all"]:
        sel = [i for i, (name, _) in enumerate(before) if kind in ("all", name)]
        b = np.array([before[i][1] for i in sel])
        cells = [f"{np.median(b):.2f} / {b.max():.2f}"]
        for n in cfgs:
            a = np.array([after[n][i] for i in sel])
            over = f", {(a > 3).sum()} over 3°" if kind == "all" else ""
            cells.append(f"{np.median(a):.2f} / {a.max():.2f}{over}")
        print(f"| {kind} | {len(sel)} | " + " | ".join(cells) + " |")
    for n in cfgs:
        print(f"{n} views: {seconds[n] / len(before):.2f} s per object")
    return 0


if __name__ == "__main__":
    sys.exit(main())
