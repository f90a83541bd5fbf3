"""Field benchmark and acceptance run: train on a simulated scan with ground truth and print a
table of rays/s, samples/s, held-out PSNR, surface error and free-space occupancy against wall
time; then the camera pose error before / after refinement and the final (composite) figures.

    .venv/bin/python bench/field_bench.py --dataset /tmp/sim78 --budget 180 --out /tmp/field_bench
    .venv/bin/python bench/field_bench.py --quick           # analytic scene, ~1 min, CI-sized

Without --dataset (and without --quick) the default simulated 78-view scan is rendered first
with ``fitngp sim render``. Surface error: median |field depth − true depth| at object pixels
(truth masks) of the held-out views, rendered from the TRUE camera poses (the fit works in the
base frame, so pose refinement must land the geometry there). Free space: cells that some view's
true depth proves empty (more than 3 mm in front of the surface), and how many of them the
occupancy grid still marks occupied. Timings on a shared 2-core machine are noisy.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fitngp.dataset import load_dataset  # noqa: E402
from fitngp.fitting.field import Field, train_field  # noqa: E402
from fitngp.fitting.field.data import camera_dirs  # noqa: E402
from fitngp.fitting.field.model import FieldModel  # noqa: E402


def read_mask(path: Path) -> np.ndarray | None:
    import cv2

    if not path.is_file():
        return None
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


class Truth:
    def __init__(self, root: Path, ds, frames: list[int]):
        t = json.loads((root / "truth.json").read_text())
        by_view = {int(c["view_index"]): np.asarray(c["base_T_cam"], float) for c in t["cameras"]}
        self.views = []
        for i in frames:
            f = ds.frames[i]
            v = f.view_index if f.view_index is not None else i
            depth = np.load(root / "truth" / f"depth_{v:04d}.npy")
            mask = read_mask(root / "truth" / f"mask_{v:04d}.png")
            self.views.append((i, by_view[v], f.intrinsics, depth, mask))

    def surface_error(self, field: Field, max_pixels: int = 6000) -> tuple[float, float, int]:
        """Median and p90 |depth error| in mm at object pixels, field rendered from true poses."""
        errs = []
        rng = np.random.default_rng(0)
        for _, T, K, depth, mask in self.views:
            obj = (mask > 0) if mask is not None else np.isfinite(depth)
            idx = np.flatnonzero(obj.ravel() & np.isfinite(depth.ravel()))
            if idx.size == 0:
                continue
            if idx.size > max_pixels:
                idx = rng.choice(idx, max_pixels, replace=False)
            dc = torch.from_numpy(camera_dirs(K)[idx]).to(field.device)
            R = torch.as_tensor(T[:3, :3], dtype=torch.float32, device=field.device)
            o = torch.as_tensor(T[:3, 3], dtype=torch.float32, device=field.device).expand(len(idx), 3)
            r = field.render_rays(o, dc @ R.T)
            z = (r["t_median"] * dc[:, 2]).cpu().numpy()
            ok = r["valid"].cpu().numpy()
            errs.append(np.abs(z[ok] - depth.ravel()[idx][ok]))
        e = np.concatenate(errs) * 1000 if errs else np.array([np.nan])
        return float(np.median(e)), float(np.percentile(e, 90)), int(e.size)

    def free_space_cells(self, model: FieldModel, n: int = 60000, margin: float = 0.003, seed: int = 0):
        """Random occupancy cells proven empty by some view's true depth: (cell index, count)."""
        X, Y, Z = model.occupancy.shape
        rng = np.random.default_rng(seed)
        cells = rng.integers(0, [X, Y, Z], size=(n, 3))
        lo = model.box_min.cpu().numpy()
        vox = (model.box_max.cpu().numpy() - lo) / np.array([X, Y, Z])
        p = lo + (cells + 0.5) * vox
        free = np.zeros(n, bool)
        for _, T, K, depth, _ in self.views:
            pc = (p - T[:3, 3]) @ T[:3, :3]
            z = pc[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = np.round(K.fx * pc[:, 0] / z + K.cx).astype(np.int64)
                v = np.round(K.fy * pc[:, 1] / z + K.cy).astype(np.int64)
            ok = (z > 0.01) & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
            dz = np.full(n, -np.inf)
            dz[ok] = depth[v[ok], u[ok]]
            free |= ok & (z < dz - margin - 0.5 * vox.max())
        return cells[free]


def occupied_free_fraction(model: FieldModel, free_cells: np.ndarray) -> float:
    if len(free_cells) == 0:
        return float("nan")
    occ = model.occupancy.cpu().numpy()
    X, Y, Z = occ.shape
    # free cells were drawn at the final resolution; map them to this model's grid
    return float(occ[np.minimum(free_cells[:, 0], X - 1), np.minimum(free_cells[:, 1], Y - 1),
                     np.minimum(free_cells[:, 2], Z - 1)].mean())


def _fmt(x, nd: int = 2) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", help="simulated dataset with truth.json (default: render the default scan)")
    ap.add_argument("--budget", type=float, default=180.0)
    ap.add_argument("--out", default="/tmp/field_bench")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: leave as is)")
    ap.add_argument("--quick", action="store_true", help="analytic tiny scene, short budget")
    ap.add_argument("--no-local", action="store_true", help="global field only")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a FieldConfig key (Python literal), e.g. --set batch_rays=8192")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from fitngp.config import load_config

    cfg = load_config().field
    if args.quick:
        from fitngp.fitting.field.synthetic import write_scene

        ds_dir = out / "analytic"
        if not (ds_dir / "transforms.json").is_file():
            write_scene(ds_dir, n_views=30, width=160, height=120)
        cfg = replace(cfg, half_extent_xy=0.06, height=0.04, downscale=1, table_texel=0.001, eval_downscale=1,
                      budget_s=min(args.budget, 45.0), eval_every_s=10.0)
    else:
        ds_dir = Path(args.dataset) if args.dataset else out / "sim78"
        if not (ds_dir / "transforms.json").is_file():
            print(f"rendering the default simulated scan into {ds_dir} ...", flush=True)
            subprocess.run([sys.executable, "-m", "fitngp.cli", "sim", "render", "--out", str(ds_dir)], check=True)
        cfg = replace(cfg, budget_s=args.budget)
    import ast

    for kv in args.set:
        k, v = kv.split("=", 1)
        cfg = replace(cfg, **{k: ast.literal_eval(v)})
    if args.no_local:
        cfg = replace(cfg, local_fields=False)
    ds = load_dataset(ds_dir)
    snaps: list = []
    t0 = time.perf_counter()
    field, rep = train_field(ds, cfg, out / "field", keep_snapshots=snaps,
                             progress=lambda e: print(f"  [{e.elapsed:6.1f}s] {e.phase} step {e.step} loss {e.loss:.5f}"
                                                      f" psnr {e.psnr} spr {e.samples_per_ray:.1f}", flush=True)
                             if e.step % 200 == 0 else None)
    wall = time.perf_counter() - t0
    from fitngp.fitting.field.train import _split

    _, hold = _split(len(ds), cfg.holdout_every)
    truth = Truth(ds_dir, ds, hold)
    free = truth.free_space_cells(field.model)
    rows = []
    prev_t, prev_step, prev_samples = 0.0, 0, 0.0
    batch = cfg.batch_rays
    for s in snaps:
        m = FieldModel(field.model.box_min.cpu().numpy(), field.model.box_max.cpu().numpy(), s["model"]["voxel"],
                       cfg.colour_voxel_ratio, cfg.colour_features, cfg.table_texel, cfg.density_scale,
                       cfg.step_ratio, device=field.device)
        m.load_grid_state(s["model"])
        f = Field(m)
        med, p90, _ = truth.surface_error(f)
        dt = max(s["elapsed"] - prev_t, 1e-9)
        rows.append((s["elapsed"], s["step"], (s["step"] - prev_step) * batch / dt, (s["samples"] - prev_samples) / dt,
                     s["psnr"], med, p90, m.voxel * 1000, occupied_free_fraction(m, free)))
        prev_t, prev_step, prev_samples = s["elapsed"], s["step"], s["samples"]
    med, p90, n = truth.surface_error(field)
    g_med, g_p90, _ = truth.surface_error(Field(field.model))
    print()
    print(f"dataset {ds_dir}: {len(ds)} views, {ds.frames[0].intrinsics.width}x{ds.frames[0].intrinsics.height}; "
          f"device {rep['device']}, torch threads {torch.get_num_threads()}, budget {cfg.budget_s:.0f} s "
          f"(wall {wall:.0f} s incl. setup)")
    print("| wall s | step | rays/s | samples/s | held-out PSNR dB | surface err median (p90) mm | voxel mm "
          "| free space occupied |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        ps = f"{r[4]:.2f}" if r[4] is not None else "-"
        print(f"| {r[0]:.0f} | {r[1]} | {r[2]:.0f} | {r[3]:.0f} | {ps} | {r[5]:.2f} ({r[6]:.2f}) | {r[7]:.1f} "
              f"| {100 * r[8]:.1f}% |")
    print()
    print(f"final global field: held-out PSNR {_fmt(rep['held_out_psnr'])} dB, surface error median {g_med:.2f} mm "
          f"(p90 {g_p90:.2f}), free space occupied {100 * occupied_free_fraction(field.model, free):.1f}% "
          f"({len(free)} proven-free cells sampled), overall occupied {100 * rep['occupied_fraction']:.1f}%")
    print(f"global training: {rep['rays_per_s']:.0f} rays/s, {rep['samples_per_s']:.0f} samples/s, "
          f"{rep['samples_per_ray']:.1f} samples/ray at the end, {rep['steps']} steps")
    if rep.get("local_fields"):
        for i, lf in enumerate(rep["local_fields"]):
            size = np.array(lf["box_max"]) - np.array(lf["box_min"])
            print(f"local field {i}: box {np.round(size * 1000).astype(int).tolist()} mm, voxel "
                  f"{lf['voxel_m'] * 1000:.2f} mm, {lf['rays']} rays, {lf['steps']} steps in {lf['seconds']:.1f} s, "
                  f"train PSNR {_fmt(lf['train_psnr'])} dB, {lf['rays_per_s']:.0f} rays/s")
        print(f"composite (global + local): surface error median {med:.2f} mm (p90 {p90:.2f}) over {n} object pixels")
    if rep.get("camera_error_before"):
        b, a = rep["camera_error_before"], rep["camera_error_after"]
        print(f"camera pose error vs truth (training views, median): before {b['translation_mm_median']:.2f} mm / "
              f"{b['rotation_deg_median']:.3f}°, after {a['translation_mm_median']:.2f} mm / "
              f"{a['rotation_deg_median']:.3f}°"
              + (f"; workspace in the camera frames {b['workspace_mm_median']:.2f} → {a['workspace_mm_median']:.2f} mm"
                 if "workspace_mm_median" in b else ""))
    pr = rep["pose_refinement"]
    print(f"pose refinement: rollbacks {pr['rollbacks']}, shared correction "
          f"{pr.get('shared_correction_translation_mm', 0):.2f} mm / "
          f"{pr.get('shared_correction_rotation_deg', 0):.3f}°")
    summary = {"rows": rows, "report": rep, "surface_error_mm": {"composite_median": med, "composite_p90": p90,
                                                                 "global_median": g_med, "global_p90": g_p90}}
    (out / "bench.json").write_text(json.dumps(summary, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
