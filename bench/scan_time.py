"""Scan-time benchmark (not a test): arm time of the hemispherical scan and its planning time.

    .venv/bin/python bench/scan_time.py            # the table below, ~1 min on 2 cores
    .venv/bin/python bench/scan_time.py --quick    # the default limits only

Arm time = trajectories (ruckig, rest to rest) + settle before each capture + capture
(``scan.capture_s``, exposure + transfer at rest). It is the plan's own account; the simulated
arm executes exactly those samples (a test checks simulated time == motion + settle).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fitngp.cell.scan import plan_scan  # noqa: E402
from fitngp.config import Config, with_overrides  # noqa: E402


def rings_for(n: int, base=(24, 22, 18, 14)) -> tuple[int, ...]:
    per = [max(1, int(round(k * n / sum(base)))) for k in base]
    per[0] += n - sum(per)
    return tuple(per)


def measure(cfg: Config, repeats: int = 1) -> tuple[float, float, float, float, int, float]:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        plan = plan_scan(cfg, np.array(cfg.arm.home))
        best = min(best, time.perf_counter() - t0)
    return plan.arm_time_s, plan.motion_s, plan.settle_total_s, plan.capture_s * len(plan), len(plan), best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    base = Config()
    a = base.arm
    print(f"default limits: v {a.max_velocity} rad/s, a {a.max_acceleration} rad/s², j {a.max_jerk} rad/s³; "
          f"settle {base.scan.settle_s} s, capture {base.scan.capture_s} s; 2 ms samples\n")
    limit_sets = [(a.max_velocity, a.max_acceleration, a.max_jerk)]
    if not args.quick:
        limit_sets = [(1.05, 1.4, 15.0), (1.0, 2.0, 20.0), (1.5, 3.0, 30.0), (1.5, 4.0, 40.0), (2.0, 6.0, 60.0)]
        if (a.max_velocity, a.max_acceleration, a.max_jerk) not in limit_sets:
            limit_sets.insert(0, (a.max_velocity, a.max_acceleration, a.max_jerk))
    print("78 views, limits → time")
    print(f"{'v rad/s':>8} {'a rad/s²':>9} {'j rad/s³':>9} | {'arm s':>6} {'move s':>7} {'settle s':>8} "
          f"{'capture s':>9} | {'plan s':>6}")
    for v, acc, j in limit_sets:
        cfg = with_overrides(base, arm={"max_velocity": v, "max_acceleration": acc, "max_jerk": j})
        arm_s, move_s, settle_s, cap_s, n, plan_s = measure(cfg)
        print(f"{v:8.2f} {acc:9.1f} {j:9.0f} | {arm_s:6.1f} {move_s:7.1f} {settle_s:8.1f} {cap_s:9.1f} | "
              f"{plan_s:6.2f}")
    if args.quick:
        return
    print("\nscaling with the number of views (default limits)")
    print(f"{'views':>5} {'rings':>18} | {'arm s':>6} {'s/view':>6} {'move s':>7} | {'plan s':>6}")
    for n in (20, 40, 78, 120, 160):
        cfg = with_overrides(base, scan={"views_per_ring": rings_for(n), "min_views": min(20, n)})
        arm_s, move_s, settle_s, cap_s, k, plan_s = measure(cfg)
        print(f"{k:5d} {str(rings_for(n)):>18} | {arm_s:6.1f} {arm_s / k:6.2f} {move_s:7.1f} | {plan_s:6.2f}")
    print("\nsparse random subsets of the 78 (paper's reduced scans, default limits)")
    print(f"{'views':>5} | {'arm s':>6} {'s/view':>6}")
    for n in (10, 20, 40):
        cfg = with_overrides(base, scan={"views": n, "min_views": min(20, n)})
        arm_s, _, _, _, k, _ = measure(cfg)
        print(f"{k:5d} | {arm_s:6.1f} {arm_s / k:6.2f}")


if __name__ == "__main__":
    main()
