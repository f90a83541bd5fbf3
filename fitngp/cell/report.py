"""The run's report: ``report.md`` with the numbers (per object, per stage) and the overlay images."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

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



def hand_eye_line(run: RunFolder) -> str:
    """Which hand-eye the run's camera poses came from, and how old it was when the run started."""
    import datetime as dt

    from fitngp.cell.hand_eye import HandEyeInUse

    d = run.meta.get("hand_eye")
    if not isinstance(d, dict):
        return "- hand-eye: not recorded"
    used = HandEyeInUse.from_dict(d)
    if used.nominal:
        return ("- **hand-eye: NOMINAL** (the uncalibrated mount `camera.tcp_T_cam`): camera poses may be "
                "several mm off; calibrate the cell (`fitngp calibrate`) and run again")
    created = run.meta.get("created")
    at = dt.datetime.fromtimestamp(float(created), dt.timezone.utc) if created else None
    age = used.age(at).replace(" old", " before this run").replace("just now", "just before this run")
    bits = [x for x in (used.source, used.method, used.date, age, used.residual_text()) if x]
    return f"- hand-eye: `{used.path}` ({', '.join(bits)})"


def write_report(run: RunFolder, config: Any) -> Path:
    """Write ``report.md`` from what the run folder holds; returns its path."""
    lines = [f"# fitngp run {run.root.name}", ""]
    cell_name = config.cell.name or run.meta.get("cell", "")
    lines += [f"- cell: {cell_name}", f"- written: {time.strftime('%Y-%m-%d %H:%M:%S')}",
              "- config: [config.yaml](config.yaml)", hand_eye_line(run), ""]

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

