"""Camera pose refinement from an arm's per-view error: before / after against the truth.

Takes a simulated scan with ground truth (``fitngp sim render ... --out DATASET``), replaces its
believed camera poses by the TRUE ones times an error like a real arm's (part common to every
view, as a hand-eye error is; part random per view, as joint offsets and vibration are), trains
the field for a fixed number of steps and prints, before and after refinement, the camera errors
against the truth: raw, after removing the one rigid motion common to all frames (the images
cannot see it), and what the workspace sees (how far the field's box moves in each camera).

    .venv/bin/python bench/pose_refine.py --dataset /tmp/sim78 --steps 600
    .venv/bin/python bench/pose_refine.py --dataset /tmp/sim78 --steps 600 --set lr_pose_translation=0

``--set KEY=VALUE`` overrides a ``field.*`` option of the config (default config/demo.yaml).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fitngp.dataset import cam_to_gl, load_dataset  # noqa: E402
from fitngp.geometry import common_motion, pose_error  # noqa: E402


def rotvec(v: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(v).as_matrix()


def arm_errors(n: int, trans_mm: float, rot_deg: float, common: float, seed: int) -> np.ndarray:
    """(n, 4, 4) camera-frame errors with ``trans_mm`` / ``rot_deg`` RMS (norm) per view, of which
    a fraction ``common`` of the variance is shared by all views."""
    rng = np.random.default_rng(seed)
    st = trans_mm / 1000.0 / np.sqrt(3)
    sr = np.radians(rot_deg) / np.sqrt(3)
    a, b = np.sqrt(common), np.sqrt(1 - common)
    t_c, r_c = rng.normal(0, st, 3), rng.normal(0, sr, 3)
    E = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        E[i, :3, :3] = rotvec(a * r_c + b * rng.normal(0, sr, 3))
        E[i, :3, 3] = a * t_c + b * rng.normal(0, st, 3)
    return E


def perturbed_dataset(src: Path, dst: Path, trans_mm: float, rot_deg: float, common: float, seed: int) -> None:
    """``dst``: ``src``'s images and truth with believed poses = TRUE · error."""
    truth = json.loads((src / "truth.json").read_text())
    true_by_view = {int(c["view_index"]): np.asarray(c["base_T_cam"], float) for c in truth["cameras"]}
    doc = json.loads((src / "transforms.json").read_text())
    E = arm_errors(len(doc["frames"]), trans_mm, rot_deg, common, seed)
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for name in ("images", "truth"):
        (dst / name).symlink_to((src / name).resolve())
    shutil.copy(src / "truth.json", dst / "truth.json")
    for i, fr in enumerate(doc["frames"]):
        v = int(fr.get("fitngp", {}).get("view_index", fr.get("view_index", i)))
        fr["transform_matrix"] = cam_to_gl(true_by_view[v] @ E[i]).tolist()
    (dst / "transforms.json").write_text(json.dumps(doc))


def errors(P: np.ndarray, T: np.ndarray, box: tuple[np.ndarray, np.ndarray]) -> dict[str, float]:
    raw = np.array([pose_error(p, t) for p, t in zip(P, T)])
    G = common_motion(P, T)
    rel = np.array([pose_error(G @ p, t) for p, t in zip(P, T)])
    lo, hi = box
    axes = [np.linspace(lo[k], hi[k], n) for k, n in enumerate((5, 5, 3))]
    H = np.c_[np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3), np.ones(75)].T
    ws = [np.linalg.norm((np.linalg.inv(p) @ H)[:3] - (np.linalg.inv(t) @ H)[:3], axis=0).mean() for p, t in zip(P, T)]
    return {"raw_mm": float(np.median(raw[:, 0])), "raw_deg": float(np.median(raw[:, 1])),
            "rel_mm": float(np.median(rel[:, 0])), "rel_deg": float(np.median(rel[:, 1])),
            "workspace_mm": 1000 * float(np.median(ws))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", type=Path, required=True, help="a simulated scan with truth.json")
    ap.add_argument("--config", type=Path, default=ROOT / "config" / "demo.yaml")
    ap.add_argument("--steps", type=int, default=600, help="global field steps (the budget)")
    ap.add_argument("--trans-mm", type=float, default=1.5, help="per-view translation error, RMS")
    ap.add_argument("--rot-deg", type=float, default=0.4, help="per-view rotation error, RMS")
    ap.add_argument("--common", type=float, default=0.3, help="fraction of the error variance common to all views")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="field option override")
    ap.add_argument("--work", type=Path, default=Path("runs/pose_refine"))
    ap.add_argument("--json", type=Path, help="write the result here too")
    a = ap.parse_args(argv)

    from fitngp.config import load_config
    from fitngp.fitting.field import train_field

    cfg = load_config(a.config).field
    over = {}
    for kv in a.set:
        k, v = kv.split("=", 1)
        cur = getattr(cfg, k)
        if isinstance(cur, tuple):
            over[k] = tuple(float(x) for x in v.split(",") if x)
            continue
        over[k] = type(cur)(float(v)) if isinstance(cur, (int, float)) and not isinstance(cur, bool) else \
            (v.lower() in ("1", "true", "yes") if isinstance(cur, bool) else v)
    cfg = replace(cfg, max_steps=a.steps, budget_s=1e6, local_fields=False, **over)
    ds_dir = a.work / "dataset"
    perturbed_dataset(a.dataset, ds_dir, a.trans_mm, a.rot_deg, a.common, a.seed)
    ds = load_dataset(ds_dir)
    truth = json.loads((ds_dir / "truth.json").read_text())
    tb = {int(c["view_index"]): np.asarray(c["base_T_cam"], float) for c in truth["cameras"]}
    T = np.array([tb[f.view_index if f.view_index is not None else i] for i, f in enumerate(ds.frames)])
    t0 = time.perf_counter()
    field, rep = train_field(ds, cfg, a.work / "field")
    secs = time.perf_counter() - t0
    box = (np.asarray(rep["box_min"]), np.asarray(rep["box_max"]))
    train = [i for i in range(len(ds)) if not (cfg.holdout_every and i % cfg.holdout_every == cfg.holdout_every // 2)]
    before = errors(ds.poses()[train], T[train], box)
    after = errors(refined_poses(a.work / "field")[train], T[train], box)
    out = {"steps": rep["steps"], "seconds": round(secs, 1), "psnr": rep["held_out_psnr"],
           "occupied": rep["occupied_fraction"], "samples_per_ray": rep["samples_per_ray"],
           "rollbacks": rep["pose_refinement"]["rollbacks"], "overrides": over,
           "noise": {"trans_mm": a.trans_mm, "rot_deg": a.rot_deg, "common": a.common, "seed": a.seed},
           "before": before, "after": after}
    print(f"{'':8s} {'raw mm':>8s} {'raw °':>7s} {'rel mm':>8s} {'rel °':>7s} {'workspace mm':>13s}")
    for name, e in (("before", before), ("after", after)):
        print(f"{name:8s} {e['raw_mm']:8.3f} {e['raw_deg']:7.3f} {e['rel_mm']:8.3f} {e['rel_deg']:7.3f} "
              f"{e['workspace_mm']:13.3f}")
    print(f"steps {out['steps']}, {out['seconds']} s, held-out PSNR {out['psnr']:.2f} dB, occupied "
          f"{out['occupied']:.3f}, samples/ray {out['samples_per_ray']}, rollbacks {out['rollbacks']}, "
          f"overrides {over or 'none'}")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(out, indent=1))
    return 0


def refined_poses(field_dir: Path) -> np.ndarray:
    """(N, 4, 4) refined base_T_cam from the field's ``transforms_refined.json``."""
    from fitngp.dataset import gl_to_cam

    doc = json.loads((field_dir / "transforms_refined.json").read_text())
    return np.array([gl_to_cam(np.asarray(fr["transform_matrix"], float)) for fr in doc["frames"]])


if __name__ == "__main__":
    raise SystemExit(main())
