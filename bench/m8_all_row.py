"""The M8 protocol's "all" row alone: each scene's whole 78-view scan, a fresh field at the cell's
step budget, proposals and the fit, scored against the truth; prints one row per scene and the pooled
row (found, the paper's pair error, absolute error). A regression check for changes to the field or
the fit (the whole `fitngp bench paper` also runs the curves and ablations: hours here).

    fitngp calibrate --headless --sim --out runs/calibration     # the hand-eye config/demo.yaml reads
    .venv/bin/python bench/m8_all_row.py --config config/demo.yaml --work runs/m8_all --json OUT.json

Scans are cached under ``--work`` (``scan_SCENE``); each case's summary is ``SCENE-all.json`` there
(``--report`` tabulates those again without running anything).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fitngp.bench import paper as P  # noqa: E402
from fitngp.bench.store import markdown_table  # noqa: E402
from fitngp.config import load_config  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=ROOT / "config" / "demo.yaml")
    ap.add_argument("--scenes", default="m8_1,m8_2,m8_3,m8_4")
    ap.add_argument("--steps", type=int, default=800, help="global field steps (local fields: --local-steps)")
    ap.add_argument("--local-steps", type=int, default=60)
    ap.add_argument("--cap", type=float, default=3000.0, help="the field's wall-clock cap, s (flagged when it bites)")
    ap.add_argument("--work", type=Path, default=Path("runs/m8_all"))
    ap.add_argument("--json", type=Path, help="write the rows here too")
    ap.add_argument("--report", action="store_true", help="only tabulate the cases stored under --work")
    a = ap.parse_args()
    cfg = load_config(a.config)
    proto = replace(P.FULL, max_steps=a.steps, local_steps=a.local_steps, budget_s=a.cap)
    a.work.mkdir(parents=True, exist_ok=True)
    cases = []
    for scene in a.scenes.split(","):
        stored = a.work / f"{scene}-all.json"
        if a.report:
            cases.append(json.loads(stored.read_text()))
            continue
        t = time.time()
        root = P.scan_scene(cfg, proto, scene, a.work)
        case = P.run_case(cfg, proto, scene, root, a.work, f"{scene}-all")
        case["wall_s"] = round(time.time() - t, 1)
        stored.write_text(json.dumps(case, default=str))
        cases.append(case)
        print(f"{scene}: done in {case['wall_s']:.0f} s", flush=True)

    def row(name: str, cs: list[dict]) -> dict:
        p = P.pooled(cs)  # the paper's medians over all pairs / objects of the cases
        return {"scene": name, "found": p["found"], "objects": p["objects"],
                "within_5mm_5deg": int(round(p["success_5"] * p["objects"])),
                **{k: p[k] for k in ("pair_mm", "pair_deg", "abs_mm", "abs_deg")},
                "field_steps": [c["field_steps"] for c in cs], "psnr": [round(c["psnr"], 2) for c in cs],
                "field_s": [round(c["field_s"]) for c in cs]}

    rows = [row(c["scene"], [c]) for c in cases] + [row("all", cases)]
    print(markdown_table(
        ["scene", "found", "within 5 mm / 5°", "pair median mm / °", "absolute median mm / °", "field steps",
         "PSNR dB"],
        [[r["scene"], f"{r['found']}/{r['objects']}", r["within_5mm_5deg"], f"{r['pair_mm']:.2f} / {r['pair_deg']:.2f}",
          f"{r['abs_mm']:.2f} / {r['abs_deg']:.2f}", ", ".join(map(str, r["field_steps"])),
          ", ".join(map(str, r["psnr"]))] for r in rows]))
    if a.json:
        conf = a.config.resolve()
        conf_name = str(conf.relative_to(ROOT)) if conf.is_relative_to(ROOT) else conf.name
        a.json.write_text(json.dumps({"config": conf_name, "steps": a.steps, "local_steps": a.local_steps,
                                      "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
