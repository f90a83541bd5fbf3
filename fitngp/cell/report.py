"""The run's report: ``report.md`` with the numbers (per object, per stage) and the overlay images."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from fitngp.cell.runs import JOB_STAGES, RunFolder
from fitngp.io import atomic_write_text


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None


def truth_summary(truth: dict) -> str:
    """One line: found / missed / phantoms and the median and worst errors (fit_report.json's truth)."""
    found = truth.get("found", truth.get("matched", 0))
    phantoms = truth.get("phantom_names")
    if phantoms is None:
        phantoms = truth["phantoms"] if isinstance(truth.get("phantoms"), list) else []
    line = f"ground truth: {found} of {truth.get('objects', 0)} objects found"
    if truth.get("wrong_model"):
        line += f", {truth['wrong_model']} with the wrong model"
    if truth.get("missed"):
        line += f"; missed: {', '.join(truth['missed'])}"
    if phantoms:
        line += f"; results matching no true object: {', '.join(phantoms)}"
    med_t, med_r = truth.get("median_translation_mm"), truth.get("median_rotation_deg")
    if isinstance(med_t, (int, float)) and med_t == med_t:
        line += (f"; median {med_t:.2f} mm / {med_r:.2f}°, worst {truth['max_translation_mm']:.2f} mm / "
                 f"{truth['max_rotation_deg']:.2f}°")
    return line



def write_report(run: RunFolder, config: Any = None) -> Path:
    """Write ``report.md`` from what the run folder holds; returns its path."""
    lines = [f"# fitngp run {run.root.name}", ""]
    cell_name = getattr(getattr(config, "cell", None), "name", "") or run.meta.get("cell", "")
    lines += [f"- cell: {cell_name}", f"- written: {time.strftime('%Y-%m-%d %H:%M:%S')}",
              "- config: [config.yaml](config.yaml)", ""]

    tf = _read_json(run.scan_dir / "transforms.json")
    n_views = len(tf.get("frames", [])) if isinstance(tf, dict) else 0
    lines += ["## Stages", "", "| stage | status | seconds |", "| --- | --- | ---: |"]
    for s in JOB_STAGES:
        e = run.meta["stages"].get(s.value, {})
        secs = e.get("seconds")
        lines.append(f"| {s.value} | {e.get('status', '-')} | {'' if secs is None else f'{secs:.1f}'} |")
    lines += ["", f"Scan: {n_views} views in [scan/](scan/transforms.json).", ""]

    rep = _read_json(run.field_dir / "cell_report.json") or _read_json(run.field_dir / "report.json")
    if isinstance(rep, dict) and rep:
        lines += ["## Field", ""]
        for k, v in rep.items():
            if isinstance(v, (int, float, str, bool)):
                lines.append(f"- {k}: {v:.4g}" if isinstance(v, float) else f"- {k}: {v}")
        lines.append("")

    poses = _read_json(run.poses_path) or {}
    objects = poses.get("objects", []) if isinstance(poses, dict) else []
    lines += ["## Objects", ""]
    if objects:
        has_err = any("error" in o for o in objects)
        head = "| name | model | x mm | y mm | z mm | fitness | margin | symmetry |"
        sep = "| --- | --- | ---: | ---: | ---: | ---: | ---: | --- |"
        if has_err:
            head += " error mm | error deg |"
            sep += " ---: | ---: |"
        lines += [head, sep]
        for o in objects:
            pos = o.get("position_m") or [r[3] for r in o["base_T_obj"][:3]]
            spin = " (spin not observable)" if o.get("spin_observable") is False else ""
            row = (f"| {o.get('name', '')} | {o.get('model', '')} | "
                   + " | ".join(f"{1000 * v:.2f}" for v in pos)
                   + f" | {o.get('fitness', float('nan')):.3f} | {o.get('margin', float('nan')):.3f} | "
                     f"{o.get('symmetry', '')}{spin} |")
            if has_err:
                e = o.get("error") or {}
                te, re_ = e.get("translation_mm"), e.get("rotation_deg")
                row += f" {'-' if te is None else f'{te:.2f}'} | {'-' if re_ is None else f'{re_:.2f}'} |"
            lines.append(row)
        if has_err:
            errs = [o["error"] for o in objects if "error" in o]
            lines += ["", f"Worst error vs ground truth: {max(e.get('translation_mm', 0) for e in errs):.2f} mm, "
                          f"{max(e.get('rotation_deg', 0) for e in errs):.2f}° (symmetry-aware)."]
    else:
        lines.append("No objects were fitted.")
    fit_rep = _read_json(run.root / "fit_report.json") or {}
    truth = fit_rep.get("truth") if isinstance(fit_rep, dict) else None
    if truth:
        lines += ["", truth_summary(truth)[0].upper() + truth_summary(truth)[1:] + "."]
    for u in (fit_rep.get("unexplained") or []) if isinstance(fit_rep, dict) else []:
        lines.append(f"- unexplained cluster at {[round(1000 * v, 1) for v in u['centre_m']]} mm "
                     f"(best: {u['best_model']}, fitness {u['best_fitness']})")
    lines.append("")

    images = sorted(run.overlays_dir.glob("*.png")) if run.overlays_dir.is_dir() else []
    if images:
        lines += ["## Overlays", "", "Fitted model silhouettes (magenta) over captured views.", ""]
        for p in images:
            lines.append(f"![{p.stem}](overlays/{p.name})")
        lines.append("")
    atomic_write_text(run.report_path, "\n".join(lines))
    return run.report_path


# ---------------------------------------------------------------------------------------------
# overlays: model silhouettes over captured views (magenta, as in the paper's figures)

MAGENTA = (255, 0, 255)


def _posed_points(model: Any, T: np.ndarray) -> np.ndarray:
    P = np.asarray(model.points, float)
    return P @ T[:3, :3].T + T[:3, 3]


def _project(points: np.ndarray, base_T_cam: np.ndarray, K: Any) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and a mask of the points in front of the camera (OpenCV model with distortion)."""
    import cv2

    from fitngp.geometry import invert

    cam_T_base = invert(base_T_cam)
    pc = points @ cam_T_base[:3, :3].T + cam_T_base[:3, 3]
    front = pc[:, 2] > 1e-3
    uv = np.zeros((len(points), 2))
    if front.any():
        px, _ = cv2.projectPoints(pc[front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K.K,
                                  np.asarray(K.dist, float))
        uv[front] = px.reshape(-1, 2)
    return uv, front


def write_overlays(run: RunFolder, catalogue: Any, results: list, views: int = 3, crop_px: int = 96) -> list[Path]:
    """Draw every fitted model's surface samples over ``views`` captured views (spread over the
    scan) into ``overlays/view_XXXX.png``, and one crop per object (``overlays/<name>.png``) from
    the view that sees it most squarely. Poses of the cameras: the field's refined ones when it
    wrote them, else the scan's."""
    from fitngp.dataset import load_dataset
    from fitngp.io import read_image, write_image

    ds = load_dataset(run.scan_dir)
    poses = ds.poses()
    refined = run.field_dir / "transforms_refined.json"
    if refined.is_file():
        try:
            rds = load_dataset(refined)
            by_view = {f.view_index: f.base_T_cam for f in rds.frames}
            poses = np.stack([by_view.get(f.view_index, f.base_T_cam) for f in ds.frames])
        except Exception:  # a refined file that does not load: draw with the scan's poses
            pass
    models = {m.name: m for m in (catalogue.models if hasattr(catalogue, "models") else catalogue)}
    posed = [(r.name, _posed_points(models[r.model], r.base_T_obj)) for r in results if r.model in models]
    out: list[Path] = []
    if not posed:
        return out
    picks = sorted({int(round(x)) for x in np.linspace(0, len(ds) - 1, min(views, len(ds)))})
    for i in picks:
        img = read_image(ds.root / ds.frames[i].file_path).copy()
        K = ds.frames[i].intrinsics
        for _name, P in posed:
            _draw(img, *_project(P, poses[i], K))
        p = run.overlays_dir / f"view_{ds.frames[i].view_index if ds.frames[i].view_index is not None else i:04d}.png"
        write_image(p, img)
        out.append(p)
    # one crop per object, from the view whose optical axis points most directly at it
    for name, P in posed:
        c = P.mean(axis=0)
        dirs = c[None, :] - poses[:, :3, 3]
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        i = int(np.argmax(np.einsum("ij,ij->i", dirs, poses[:, :3, 2])))
        img = read_image(ds.root / ds.frames[i].file_path).copy()
        K = ds.frames[i].intrinsics
        uv, front = _project(P, poses[i], K)
        _draw(img, uv, front)
        u0, v0 = np.median(uv[front], axis=0) if front.any() else (K.width / 2, K.height / 2)
        h = max(8, min(crop_px, K.width, K.height) // 2)
        x0 = int(np.clip(u0 - h, 0, max(0, K.width - 2 * h)))
        y0 = int(np.clip(v0 - h, 0, max(0, K.height - 2 * h)))
        p = run.overlays_dir / f"{name}.png"
        write_image(p, img[y0:y0 + 2 * h, x0:x0 + 2 * h])
        out.append(p)
    return out


def _draw(img: np.ndarray, uv: np.ndarray, front: np.ndarray) -> None:
    h, w = img.shape[:2]
    px = np.round(uv[front]).astype(int)
    ok = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    px = px[ok]
    img[px[:, 1], px[:, 0]] = MAGENTA
