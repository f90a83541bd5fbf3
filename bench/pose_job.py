"""The job on the camera poses the cell believes against the same job on the TRUE poses.

    .venv/bin/python bench/pose_job.py [--config config/arm_error.yaml] [--scan SCAN] \\
        [--work runs/pose_job] [--json OUT.json] [--reuse]

Renders the config's scan once (``fitngp sim render``: the real scan path on the simulated cell,
whose arm carries a real arm's pose error there), or takes ``--scan``. Then runs ``fitngp fit``
(field, proposals, fit: the job's stages after the scan) on it twice with the same config: on the
poses the cell believes, and on a copy whose poses are the TRUE ones from ``truth.json``. Prints
the camera error before and after refinement (rigid: the one motion common to all frames
removed, since images cannot see it), and each job's object errors against the truth: absolute,
with that common motion removed from the fitted poses as from the cameras, and the paper's pair
errors (which no common motion changes). #23 asks for the believed-pose job's object errors
within 20 % of the true-pose job's.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

sys.path.insert(0, str(ROOT / "bench"))

from pose_refine import perturbed_dataset, refined_poses  # noqa: E402


def true_pose_dataset(src: Path, dst: Path) -> None:
    """``dst``: ``src``'s images and truth, its believed poses replaced by the TRUE ones (the
    pose bench's copy with no error)."""
    perturbed_dataset(src, dst, trans_mm=0.0, rot_deg=0.0, common=0.0, seed=0)


def _errors_without_the_common_motion(scan: Path, out: Path, per: list[dict], models: dict) -> tuple[list, list]:
    """The found objects' errors (mm, deg) once the one rigid motion that best maps the refined
    cameras onto the TRUE ones is applied to the fitted poses too: no image sees that motion (it
    moves every camera and the scene alike), so it is the cell's absolute error, not the job's.
    ``models``: name → ObjectModel; poses.json and the truth are in each mesh file's frame, the
    errors are taken in the model's canonical one, as the fit's own scores are."""
    from fitngp.fitting.results import load_truth
    from fitngp.geometry import common_motion

    truth, doc = load_truth(scan / "truth.json")
    true_by_view = {int(c["view_index"]): np.asarray(c["base_T_cam"], float) for c in doc["cameras"]}
    frames = json.loads((scan / "transforms.json").read_text())["frames"]   # the refined file's order
    views = [int(fr.get("fitngp", {}).get("view_index", fr.get("view_index", i))) for i, fr in enumerate(frames)]
    G = common_motion(refined_poses(out / "field"), np.array([true_by_view[v] for v in views]))
    objects = json.loads((out / "poses.json").read_text())["objects"]
    est = {o["name"]: np.asarray(o["base_T_obj"], float) for o in objects}
    tru = {o.name: o.base_T_obj for o in truth}
    mm, deg = [], []
    for p in per:
        m = models[p["model"]]
        T, Tt = m.from_file_frame(G @ est[p["found"]]), m.from_file_frame(tru[p["truth"]])
        mm.append(1000 * float(np.linalg.norm(T[:3, 3] - Tt[:3, 3])))
        deg.append(float(m.symmetry.rotation_error_deg(T[:3, :3], Tt[:3, :3])))
    return mm, deg


def run_fit(scan: Path, config: Path, out: Path, models: dict, reuse: bool = False) -> dict:
    """``fitngp fit`` of ``scan`` into ``out`` (``reuse``: a finished one there is scored again)."""
    if not (reuse and (out / "fit_report.json").is_file()):
        cmd = [sys.executable, "-m", "fitngp.cli", "fit", str(scan), "--config", str(config), "--out", str(out),
               "--truth", str(scan / "truth.json")]
        subprocess.run(cmd, check=True, cwd=ROOT)
    rep = json.loads((out / "fit_report.json").read_text())
    field = json.loads((out / "field" / "report.json").read_text())
    t = rep["truth"]
    per = [p for p in t["per_object"] if p.get("found")]
    rel_mm, rel_deg = _errors_without_the_common_motion(scan, out, per, models)
    return {"objects": t["objects"], "found": t["found"], "phantoms": t["phantoms"],
            "within_5mm_5deg": sum(1 for p in per if p["translation_mm"] <= 5 and p["rotation_deg"] <= 5),
            "median_mm": t["median_translation_mm"], "median_deg": t["median_rotation_deg"],
            "pairs_median_mm": t["pairs_median_mm"], "pairs_median_deg": t["pairs_median_deg"],
            "rigid_median_mm": float(np.median(rel_mm)), "rigid_median_deg": float(np.median(rel_deg)),
            "per_object": {p["truth"]: [round(p["translation_mm"], 3), round(p["rotation_deg"], 2)] for p in per},
            "field_steps": field.get("steps"), "held_out_psnr": field.get("held_out_psnr"),
            "cameras": {when: {k: round(v, 4) for k, v in (field.get(f"camera_error_{when}") or {}).items()
                               if k.startswith(("rigid_", "similarity_", "translation_mm_median",
                                                "rotation_deg_median"))}
                        for when in ("before", "after")}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", type=Path, default=ROOT / "config" / "arm_error.yaml")
    ap.add_argument("--scan", type=Path, help="a simulated scan with truth.json (default: render one)")
    ap.add_argument("--work", type=Path, default=Path("runs/pose_job"))
    ap.add_argument("--json", type=Path, help="write the result here too")
    ap.add_argument("--reuse", action="store_true", help="score the jobs already finished in --work again")
    a = ap.parse_args(argv)
    work = a.work.resolve()
    scan = a.scan
    if scan is None:
        scan = work / "scan"
        if not (scan / "truth.json").is_file():
            subprocess.run([sys.executable, "-m", "fitngp.cli", "sim", "render", "--config", str(a.config),
                            "--out", str(scan)], check=True, cwd=ROOT)
    scan = scan.resolve()
    if not (a.reuse and (work / "scan_true_poses" / "transforms.json").is_file()):
        true_pose_dataset(scan, work / "scan_true_poses")
    from fitngp.config import load_config
    from fitngp.fitting.catalogue import load_catalogue

    cfg = load_config(a.config)
    models = {m.name: m for m in load_catalogue(cfg.resolve(cfg.objects.catalogue), n_points=256).models}
    jobs = {"believed poses": run_fit(scan, a.config, work / "believed", models, a.reuse),
            "TRUE poses": run_fit(work / "scan_true_poses", a.config, work / "true", models, a.reuse)}
    b, t = jobs["believed poses"], jobs["TRUE poses"]
    print("| camera poses | found | within 5 mm / 5° | median mm / ° | the common motion removed: median mm / ° "
          "| pair median mm / ° | field steps |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, j in jobs.items():
        print(f"| {name} | {j['found']}/{j['objects']} | {j['within_5mm_5deg']} | {j['median_mm']:.2f} / "
              f"{j['median_deg']:.2f} | {j['rigid_median_mm']:.2f} / {j['rigid_median_deg']:.2f} "
              f"| {j['pairs_median_mm']:.2f} / {j['pairs_median_deg']:.2f} | {j['field_steps']} |")
    ratio = {k: b[k] / t[k] for k in ("median_mm", "median_deg", "rigid_median_mm", "rigid_median_deg",
                                      "pairs_median_mm", "pairs_median_deg")}
    print("believed / TRUE: " + ", ".join(f"{k} {v:.2f}x" for k, v in ratio.items()))
    print("cameras (believed):", json.dumps(b["cameras"]))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"config": str(a.config), "jobs": jobs, "ratio": ratio}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
