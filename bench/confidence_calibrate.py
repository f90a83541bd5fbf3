"""Calibrate the fit's confidence on simulated results with truth; print its reliability curve.

Inputs: case files of ``bench/confidence_cases.py`` (``OUT/cases/*.json``) and/or the JSON beside
a ``bench/rescan_bench.py`` table (before and after the rescans). Every reported object is one
sample: its features (``confidence_features``) and whether it is within 5 mm / 5° of the truth
(a result matching no true object is not). Fits ``fit.confidence_weights`` by L2 logistic regression,
and reports the reliability of the configured weights and of the fitted ones, in sample and leaving
each case out in turn.

    .venv/bin/python bench/confidence_calibrate.py docs/bench/rescan/calib_views10_round1.json \
        docs/bench/rescan/calib_cov30_round1.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def samples(paths: list[Path]) -> list[tuple[str, dict]]:
    out = []
    for p in paths:
        doc = json.loads(p.read_text())
        for case in doc if isinstance(doc, list) else [doc]:
            name = case.get("key") or case.get("case")
            groups = ([("", case["per_object"])] if "per_object" in case else
                      [("-off", case["per_object_off"]), ("-on", case["per_object_on"])])
            for tag, objs in groups:
                for o in objs:
                    f = o.get("features") or o.get("confidence_features")
                    if f:
                        out.append((f"{name}{tag}", {**o, "features": f}))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("inputs", type=Path, nargs="+")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--l2", type=float, default=1.0)
    a = ap.parse_args(argv)
    from fitngp.fitting.confidence import FEATURES, confidence, fit_weights, reliability
    from fitngp.fitting.config import FitConfig

    data = samples(a.inputs)
    if not data:
        raise SystemExit("no objects with confidence features in the inputs")
    X = np.array([[1.0] + [o["features"][k] for k in FEATURES[1:]] for _, o in data])
    err = [o.get("error") for _, o in data]
    y = np.array([e is not None and e["translation_mm"] <= 5 and e["rotation_deg"] <= 5 for e in err], float)
    cases = np.array([c.rsplit("-", 1)[0] if c.endswith(("-on", "-off")) else c for c, _ in data])
    w0 = np.asarray(FitConfig().confidence_weights, float)
    w = fit_weights(X, y, a.l2)
    c0 = np.array([confidence(x, w0) for x in X])
    c1 = np.array([confidence(x, w) for x in X])
    loo = np.empty(len(X))
    for c in np.unique(cases):
        m = cases == c
        if m.all():
            loo[m] = c1[m]
            continue
        wl = fit_weights(X[~m], y[~m], a.l2)
        loo[m] = [confidence(x, wl) for x in X[m]]
    lines = [f"{len(X)} results from {len(np.unique(cases))} cases; {int(y.sum())} within 5 mm / 5°, "
             f"{int(len(y) - y.sum())} not", "",
             "fitted weights (" + ", ".join(FEATURES) + "): (" + ", ".join(f"{v:.2f}" for v in w) + ")", "",
             "| confidence bin | n (configured) | within (configured) | n (fitted) | within (fitted) | "
             "n (fitted, case left out) | within (case left out) |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r0, r1, r2 in zip(reliability(c0, y), reliability(c1, y), reliability(loo, y)):
        def cell(r):
            rate = "-" if r["within"] is None else f"{100 * r['within']:.0f}%"
            return f"{r['n']} | {rate}"
        lines.append(f"| {r0['bin']} | {cell(r0)} | {cell(r1)} | {cell(r2)} |")
    for name, c in (("configured", c0), ("fitted", c1), ("case left out", loo)):
        hi = c >= 0.9
        lines.append("")
        lines.append(f"- {name}: confidence ≥ 0.9 for {int(hi.sum())} results, "
                     + (f"{100 * y[hi].mean():.0f}% of them within" if hi.any() else "none"))
    text = "\n".join(lines)
    print(text)
    if a.out:
        a.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
