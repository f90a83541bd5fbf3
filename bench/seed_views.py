"""Where each seed's views of the full protocol lie, beside what its runs found.

    .venv/bin/python bench/seed_views.py
    .venv/bin/python bench/seed_views.py --scan docs/bench/paper_full/work/scan_m8_1/scan --seeds 8

A seed draws the same view subsets on every scene (``fitngp.bench.paper.random_views`` and
``coverage_views``, the functions the protocol's plan uses), so whether a seed is hard is a
question about where its views are.
For each coverage point and seed this prints the reference view's elevation and its azimuth
from the simulated key light (``fitngp.sim.scene.default_lights``: 0° is a camera on the light's
side, 180° one that looks towards the light, at the objects' shaded sides), the cone's size, the
share of its views on the light's side, and the objects the stored runs found (pooled over the
scenes). The random subsets get the same columns, without a reference view.

It reads the scan's poses and the stored cases; it renders and trains nothing (a second or so).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def _found(cases: Path, point: str, seed: int) -> str:
    found = objects = 0
    for f in sorted(cases.glob(f"*-{point}-s{seed}.json")):
        c = json.loads(f.read_text())
        found, objects = found + c["found"], objects + c["objects"]
    return f"{found}/{objects}" if objects else "-"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scan", default="docs/bench/paper_full/work/scan_m8_1/scan",
                    help="a full scan of the protocol (the poses are the same on every scene)")
    ap.add_argument("--cases", default="docs/bench/paper_full/cases", help="the stored cases")
    ap.add_argument("--seeds", type=int, default=8)
    args = ap.parse_args(argv)
    scan, cases = Path(args.scan), Path(args.cases)
    if not (scan / "transforms.json").is_file() or not (scan / "truth.json").is_file():
        print(f"error: {scan}: no transforms.json and truth.json; run `fitngp bench paper` (it renders the "
              f"scans into OUT/work/scan_SCENE/scan) or pass --scan", file=sys.stderr)
        return 2

    from fitngp.bench.paper import camera_directions, coverage_reference, coverage_views, random_views, view_indices
    from fitngp.sim.scene import default_lights

    truth = json.loads((scan / "truth.json").read_text())
    centre = np.asarray(truth["centre"], float)
    key = default_lights(tuple(centre), float(truth["table_z"]))[0]
    key_az = np.arctan2(key.position[1] - centre[1], key.position[0] - centre[0])
    frames = json.loads((scan / "transforms.json").read_text())["frames"]
    pos = {int(f["fitngp"]["view_index"]): np.asarray(f["transform_matrix"], float)[:3, 3] for f in frames}
    views, dirs = view_indices(scan), camera_directions(scan)

    def from_light(v: int) -> float:
        """The camera's azimuth about the scene centre, from the key light's (deg, 0–180)."""
        az = np.arctan2(pos[v][1] - centre[1], pos[v][0] - centre[0])
        return float(abs(np.degrees((az - key_az + np.pi) % (2 * np.pi) - np.pi)))

    def elevation(v: int) -> float:
        r = np.linalg.norm(pos[v][:2] - centre)
        return float(np.degrees(np.arctan2(pos[v][2] - truth["table_z"], r)))

    def cols(keep: list[int]) -> str:
        side = np.mean([from_light(v) < 90 for v in keep])
        return (f"{len(keep)} | {np.mean([elevation(v) for v in keep]):.1f} | "
                f"{np.mean([from_light(v) for v in keep]):.0f} | {side:.2f}")

    print(f"key light at azimuth {np.degrees(key_az):.0f}° about the scene centre; {len(views)} views\n")
    for ang in (30, 60, 90):
        print(f"coverage {ang}°\n")
        print("| seed | ref view | ref elev ° | ref from light ° | views | mean elev ° | mean from light ° "
              "| light side | found |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for seed in range(args.seeds):
            ref, keep = coverage_reference(views, seed), coverage_views(views, dirs, ang, seed)
            found = _found(cases, f"cov{ang}", seed) if len(keep) < len(views) else "(all views)"
            print(f"| {seed} | {ref} | {elevation(ref):.0f} | {from_light(ref):.0f} | {cols(keep)} | {found} |")
        print()
    for n in (10, 20):
        print(f"{n} random views\n")
        print("| seed | views | mean elev ° | mean from light ° | light side | found |")
        print("| --- | --- | --- | --- | --- | --- |")
        for seed in range(args.seeds):
            keep = random_views(views, n, seed)
            print(f"| {seed} | {cols(keep)} | {_found(cases, f'views{n}', seed)} |")
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
