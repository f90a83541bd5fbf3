"""One curve case of the full protocol, run twice: under the scene's lights, and with the lights
turned 180° about the scene centre. Same objects, same camera poses, same views.

    .venv/bin/python bench/light_side.py m8_1-cov30-s4 --out /tmp/light_side

It asks whether a hard seed is hard because of where its views lie *relative to the light*:
seed 4's 30° cone looks towards the key light (``bench/seed_views.py``), at the parts' shaded
sides. The script writes ``OUT/SCENE_turned.yaml`` (the built-in scene with the default lights,
``fitngp.sim.scene.default_lights``, turned), renders both scans into ``OUT/work`` (~40 s each),
runs the case on both with the protocol's own ``run_case`` (the field's 180 s budget; ~6 min
each, nothing else should run beside it), and prints them beside the stored case. The two runs'
case JSONs are written to ``OUT``.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from functools import partial
from pathlib import Path

from rerun_case import _line  # bench/ is the script's folder: the same one-line summary of a case


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("key", help="a curve case, e.g. m8_1-cov30-s4 or m8_2-views10-s4")
    ap.add_argument("--config", default="config/demo.yaml")
    ap.add_argument("--stored", default="docs/bench/paper_full/cases")
    ap.add_argument("--out", default="/tmp/light_side")
    ap.add_argument("--threads", type=int, default=2, help="torch threads for the field and the fit")
    args = ap.parse_args(argv)
    m = re.fullmatch(r"(m8_\d)-(views|cov)(\d+)-s(\d+)", args.key)
    if not m:
        print(f"error: {args.key!r} is not a curve case; expected SCENE-viewsN-sS or SCENE-covA-sS, "
              f"e.g. m8_1-cov30-s4", file=sys.stderr)
        return 2
    scene, kind, x, seed = m.group(1), m.group(2), int(m.group(3)), int(m.group(4))

    import numpy as np
    import torch
    import yaml

    from fitngp.bench.paper import (
        FULL,
        _timed,
        camera_directions,
        coverage_views,
        random_views,
        run_case,
        scan_scene,
        view_indices,
    )
    from fitngp.config import load_config
    from fitngp.sim.scene import SCENE_DIR, default_lights, load_scene

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    work = out / "work"
    work.mkdir(parents=True, exist_ok=True)
    doc = yaml.safe_load((SCENE_DIR / f"{scene}.yaml").read_text())
    if doc.get("lights"):
        print(f"error: {scene} sets its own lights; this script turns the default ones", file=sys.stderr)
        return 2
    base = load_scene(scene)
    cx, cy = base.centre
    doc["lights"] = [{"position": [round(2 * cx - li.position[0], 6), round(2 * cy - li.position[1], 6),
                                   li.position[2]],
                      "intensity": li.intensity, "radius": li.radius, "shadows": li.shadows}
                     for li in default_lights(base.centre, base.table_z)]
    turned = out / f"{scene}_turned.yaml"
    turned.write_text("# written by bench/light_side.py: the default lights turned 180° about the centre\n"
                      + yaml.safe_dump(doc, sort_keys=False))
    other = load_scene(turned)
    assert all(np.allclose(a.base_T_obj, b.base_T_obj) for a, b in zip(base.objects, other.objects)), \
        "the turned scene placed its parts elsewhere"

    cfg = load_config(args.config)
    results = {}
    for label, sc in (("scene's lights", scene), ("lights turned 180°", str(turned))):
        root = scan_scene(cfg, FULL, sc, work)
        src = root / "scan"
        views = view_indices(src)
        keep = random_views(views, x, seed) if kind == "views" else coverage_views(
            views, camera_directions(src), float(x), seed)
        name = f"{Path(sc).stem}-{kind}{x}-s{seed}"
        results[label] = _timed(partial(run_case, cfg, FULL, sc, root, work, name, keep))
        (out / f"{name}.json").write_text(json.dumps(results[label], indent=1))
        print(f"{label}: {len(keep)} views", flush=True)
    stored = Path(args.stored) / f"{args.key}.json"
    if stored.is_file():
        print(_line("stored", json.loads(stored.read_text())))
    for label, r in results.items():
        print(_line(label, r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
