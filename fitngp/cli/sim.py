"""``fitngp sim render|scenes|parts``: the simulated cell from the command line.

``sim render`` runs the REAL scan path on the simulated cell: plan (IK, ruckig, safety checks) from
the simulated arm's joints, execute on :class:`~fitngp.sim.arm.SimArm`, capture with
:class:`~fitngp.sim.camera.SimCamera` (rendered from the TRUE pose), and write the dataset with
the poses the cell BELIEVES (nominal FK · nominal hand-eye) plus the ground truth beside it
(``truth.json`` with the objects and the TRUE camera poses, ``truth/depth_XXXX.npy``,
``truth/mask_XXXX.png``). Running it again on a folder that holds part of a scan resumes it.
Faults configured under ``sim.faults`` fire as they would in a run (exit 1 with the reason).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from fitngp.cell.drivers import build_drivers
from fitngp.cell.scan import plan_scan, run_scan
from fitngp.cli import out_folder
from fitngp.config import load_config, with_overrides
from fitngp.errors import InputError
from fitngp.sim.parts import write_meshes
from fitngp.sim.scene import scene_names
from fitngp.sim.truth import TruthWriter


def cmd_sim(args) -> int:
    sub = args.sim_command
    if sub == "render":
        return _render(args)
    if sub == "scenes":
        for name in scene_names():
            print(name)
        return 0
    if sub == "parts":
        for p in write_meshes(Path(args.out)):
            print(p)
        return 0
    print("usage: fitngp sim {render,scenes,parts} ... (see fitngp sim --help)", file=sys.stderr)
    return 2


def scan_overrides(scan, views: int | None) -> dict[str, Any]:
    """Scan-config changes for ``--views N``: N random views of the configured set, or more rings'
    worth of views (scaled per ring) when N exceeds it."""
    if views is None:
        return {}

    if views < 1:
        raise InputError(f"--views: {views} is not a number of views; pass N >= 1")
    total = sum(scan.views_per_ring)
    out: dict[str, Any] = {"min_views": min(scan.min_views, views)}
    if views <= total:
        out["views"] = 0 if views == total else views
        return out
    per = [max(1, int(round(n * views / total))) for n in scan.views_per_ring]
    per[0] += views - sum(per)
    out.update(views=0, views_per_ring=tuple(per))
    return out


class _RecordingRenderer:
    """Keeps the last render's depth and mask (the ground-truth maps) while the camera uses it."""

    def __init__(self, inner: Any):
        self.inner = inner
        self.last: Any = None

    def render(self, *a: Any, **kw: Any) -> Any:
        self.last = self.inner.render(*a, **kw)
        return self.last

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def _render(args) -> int:
    config = load_config(args.config)
    changes: dict[str, dict[str, Any]] = {"arm": {"driver": "sim"}, "camera": {"driver": "sim"}}
    if args.scene:
        changes["sim"] = {"scene": args.scene}
    if args.width:
        changes["camera"]["width"] = args.width
    if args.height:
        changes["camera"]["height"] = args.height
    scan = scan_overrides(config.scan, args.views)
    if scan:
        changes["scan"] = scan
    config = with_overrides(config, **changes)
    out = out_folder(args.out)
    arm, camera, _gripper = build_drivers(config)
    world = arm.world
    t0 = time.perf_counter()
    arm.connect()
    try:
        camera.connect()  # loads the scene into the world
        try:
            recorder = None
            if hasattr(camera, "_renderer") and camera._renderer is not None:
                recorder = _RecordingRenderer(camera._renderer)
                camera._renderer = recorder
            scene = world.scene
            centre = np.asarray(config.scan.centre, float)
            if np.linalg.norm(scene.centre3[:2] - centre[:2]) > 0.02:
                print(f"note: scene {scene.name!r} is centred at {scene.centre3.round(3).tolist()} but the scan "
                      f"looks at {centre.tolist()} (scan.centre)", file=sys.stderr)
            plan = plan_scan(config, arm.joint_positions())
            print(f"plan: {plan.summary()} (planned in {plan.planning_s:.2f} s)", flush=True)
            sim_info = {"errors": dataclasses.asdict(config.sim.errors), "truth": world.truth.as_dict(),
                        "render": dataclasses.asdict(config.sim.render), "seed": config.sim.seed}
            truth = TruthWriter(out, scene, sim_info)

            def on_frame(view_index: int, frame: Any, base_T_cam: np.ndarray) -> None:
                info = frame.info or {}
                last = recorder.last if recorder is not None else None
                depth = info.get("depth", getattr(last, "depth", None))
                mask = info.get("mask", getattr(last, "mask", None))
                truth.add(view_index, np.asarray(info["base_T_cam_true"], float), depth, mask)

            def progress(k: int, n: int, view_index: int = -1, message: str = "") -> None:
                if message.startswith("captured"):
                    print(f"[{k:3d}/{n}] {message}", flush=True)

            # the views key the sim's noise and faults (sim.faults.*_at_view), as in fitngp run
            result = run_scan(arm, camera, plan, out, progress=progress, on_frame=on_frame,
                              before_view=world.begin_view)
        finally:
            camera.close()
    finally:
        arm.close()
    wall = time.perf_counter() - t0
    print(f"wrote {len(result.captured)} views to {out} ({len(result.new)} new) in {wall:.1f} s; "
          f"simulated arm time {world.time:.1f} s", flush=True)
    return 0 if result.complete else 1
