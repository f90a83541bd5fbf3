"""Run one case of the full paper protocol again and print it beside its stored result.

    .venv/bin/python bench/rerun_case.py m8_4-cov90-s2 --out /tmp/rerun
    .venv/bin/python bench/rerun_case.py m8_4-cov90-s2 --stored docs/bench/paper_full/cases

It plans the protocol as ``fitngp bench paper`` does (rendering the four scans into ``OUT/work``
first, a few minutes), runs only the named case with ``--threads`` torch threads (1: what a
``--jobs 2`` worker gets on 2 cores), and prints the two results with the field's step count. Use
it to see whether a machine is comparable with the one that ran the stored cases: the field's
budget is wall-clock time, so a slower machine trains other fields.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path


def _line(name: str, case: dict) -> str:
    def med(k: str) -> float:
        return statistics.median(case[k]) if case.get(k) else float("nan")

    return (f"{name:7s} found {case['found']}/{case['objects']}  pair {med('pair_translation_mm'):.2f} mm / "
            f"{med('pair_rotation_deg'):.2f}°  PSNR {case.get('psnr') or float('nan'):.2f} dB  "
            f"wall {case.get('wall_s', '-')} s  field steps {case.get('field_steps', '-')}  cpu {case.get('cpu', '-')}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("key", help="the case, e.g. m8_4-cov90-s2 (a file name in the stored cases/)")
    ap.add_argument("--config", default="config/demo.yaml")
    ap.add_argument("--stored", default="docs/bench/paper_full/cases", help="the stored cases to compare with")
    ap.add_argument("--out", default="/tmp/rerun_case")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    stored_file = Path(args.stored) / f"{args.key}.json"
    if not stored_file.is_file():
        print(f"error: {stored_file}: no stored case {args.key!r}; pick a file name from {args.stored}/",
              file=sys.stderr)
        return 2

    import torch

    from fitngp.bench.paper import FULL, _timed, plan_paper
    from fitngp.config import load_config

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    plan, _ = plan_paper(load_config(args.config), out, FULL)
    case = next(c for c in plan if c.key == args.key)
    now = _timed(case.fn)
    (out / f"{args.key}.json").write_text(json.dumps(now, indent=1))
    print(_line("stored", json.loads(stored_file.read_text())))
    print(_line("now", now))
    return 0


if __name__ == "__main__":
    sys.exit(main())
