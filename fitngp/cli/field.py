"""``fitngp field train|render|export-mesh``: the radiance field of :mod:`fitngp.fitting.field`."""

from __future__ import annotations

import signal
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from fitngp.cli import out_folder
from fitngp.config import load_config
from fitngp.dataset import load_dataset
from fitngp.errors import InputError
from fitngp.fitting.field import load_field, train_field
from fitngp.io import write_image


def _config(args):
    return load_config(args.config)


def cmd_field(args) -> int:
    sub = args.field_command
    if sub == "train":
        return _train(args)
    if sub == "render":
        return _render(args)
    if sub == "export-mesh":
        return _export_mesh(args)
    print("usage: fitngp field train|render|export-mesh ... (see fitngp field --help)", file=sys.stderr)
    return 2


def _train(args) -> int:
    cfg = _config(args)
    fcfg = cfg.field
    if args.budget is not None:
        if args.budget <= 0:
            raise InputError("--budget: must be > 0 seconds")
        fcfg = replace(fcfg, budget_s=float(args.budget))
    if fcfg.table_z == 0.0 and cfg.cell.table_z != 0.0:
        fcfg = replace(fcfg, table_z=cfg.cell.table_z)
    dataset = load_dataset(args.dataset)
    out = out_folder(args.out)
    if args.resume and not (out / "field.pt").is_file():
        raise InputError(f"--resume: {out / 'field.pt'} does not exist")
    stop = {"flag": False}

    def on_sigint(signum, frame):  # first Ctrl-C: stop with a checkpoint; second: abort
        if stop["flag"]:
            raise KeyboardInterrupt
        stop["flag"] = True
        print("\nstopping after this step (Ctrl-C again to abort)...", file=sys.stderr)

    old = signal.signal(signal.SIGINT, on_sigint)
    last = {"t": -1e9}

    def progress(e) -> None:
        if e.elapsed - last["t"] >= 5.0:
            last["t"] = e.elapsed
            ps = f"{e.psnr:.2f} dB" if e.psnr is not None else "  -  "
            print(f"[{e.elapsed:6.1f}s] {e.phase:10s} step {e.step:6d}  loss {e.loss:.5f}  held-out PSNR {ps}  "
                  f"{e.samples_per_ray:5.1f} samples/ray  occupied {100 * e.occupied:5.1f}%", flush=True)

    try:
        field, report = train_field(dataset, fcfg, out, progress=progress, should_stop=lambda: stop["flag"],
                                    resume=args.resume)
    finally:
        signal.signal(signal.SIGINT, old)
    pr = report["pose_refinement"]
    print(f"field: {out}  ({report['steps']} steps, {report['elapsed_s']:.1f} s, {report['stopped_by']}, "
          f"{report['device']})")
    if report.get("held_out_psnr") is not None:
        print(f"held-out PSNR {report['held_out_psnr']:.2f} dB; {report['rays_per_s']:.0f} rays/s, "
              f"{report['samples_per_ray']:.1f} samples/ray, occupied {100 * report['occupied_fraction']:.1f}%")
    print(f"pose corrections: median {pr['correction_translation_mm_median']:.2f} mm / "
          f"{pr['correction_rotation_deg_median']:.3f}°, rollbacks {pr['rollbacks']}")
    if report.get("camera_error_before"):
        b, a = report["camera_error_before"], report["camera_error_after"]
        print(f"camera error vs truth (median): before {b['translation_mm_median']:.2f} mm / "
              f"{b['rotation_deg_median']:.3f}°, after {a['translation_mm_median']:.2f} mm / "
              f"{a['rotation_deg_median']:.3f}°"
              + (f"; workspace in the camera frames {b['workspace_mm_median']:.2f} → {a['workspace_mm_median']:.2f} mm"
                 if "workspace_mm_median" in b else ""))
        if "rigid_translation_mm_median" in a:
            print(f"  without the motion common to all frames (images cannot see it): rigid "
                  f"{b['rigid_translation_mm_median']:.2f} mm / {b['rigid_rotation_deg_median']:.3f}° → "
                  f"{a['rigid_translation_mm_median']:.2f} mm / {a['rigid_rotation_deg_median']:.3f}°; with a common "
                  f"scale {a['similarity_translation_mm_median']:.2f} mm / {a['similarity_rotation_deg_median']:.3f}° "
                  f"(scale {a['common_scale']:.4f})")
    for i, lf in enumerate(report.get("local_fields", [])):
        print(f"local field {i}: {lf['steps']} steps, {lf['seconds']:.1f} s, voxel {lf['voxel_m'] * 1000:.2f} mm")
    return 130 if report["stopped_by"] == "stopped" else 0


def _render(args) -> int:
    cfg = _config(args)
    field = load_field(args.field_dir, cfg.field.device)
    ds_path = args.dataset or field.meta.get("dataset")
    if not ds_path:
        raise InputError("--dataset: the field does not name its training set; pass the dataset to render")
    ds = load_dataset(ds_path)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    poses = field.refined_poses if (args.dataset is None and field.refined_poses is not None
                                    and len(field.refined_poses) == len(ds)) else ds.poses()
    for i, f in enumerate(ds.frames):
        r = field.render(poses[i], f.intrinsics)
        write_image(out / f"rgb_{i:04d}.png", (r["rgb"] * 255 + 0.5).astype(np.uint8))
        np.save(out / f"depth_{i:04d}.npy", r["depth"].astype(np.float32))
        d = r["depth"]
        fin = np.isfinite(d)
        vis = np.zeros(d.shape, np.uint8)
        if fin.any():
            lo, hi = np.percentile(d[fin], [1, 99])
            vis[fin] = (255 * (1 - np.clip((d[fin] - lo) / max(hi - lo, 1e-9), 0, 1))).astype(np.uint8)
        write_image(out / f"depth_{i:04d}.png", np.repeat(vis[..., None], 3, 2))
        print(f"rendered view {i + 1}/{len(ds)}", flush=True)
    print(f"renders: {out}")
    return 0


def _export_mesh(args) -> int:
    cfg = _config(args)
    if args.voxel <= 0:
        raise InputError("--voxel: must be > 0 m")
    field = load_field(args.field_dir, cfg.field.device)
    info = field.export_mesh(args.out, voxel=args.voxel)
    for i, lm in enumerate(field.local_models):
        p = Path(args.out)
        sub = p.with_name(f"{p.stem}_local{i}{p.suffix or '.ply'}")
        try:
            li = field.export_mesh(sub, voxel=min(args.voxel, lm.voxel), box_min=lm.box_min.cpu().numpy(),
                                   box_max=lm.box_max.cpu().numpy())
            print(f"{sub}: {li['vertices']} vertices, {li['faces']} faces")
        except InputError as e:
            print(f"{sub}: skipped ({e})")
    print(f"{args.out}: {info['vertices']} vertices, {info['faces']} faces (σ = {info['level']:.0f} 1/m)")
    return 0
