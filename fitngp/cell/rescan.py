"""The rescan stage: look again where the fit is unsure, at most ``rescan.rounds`` rounds.

Each round (docs/cell.md, "Rescans"):

1. **reasons to look**: objects whose confidence (:mod:`fitngp.fitting.confidence`) is under
   ``rescan.confidence_threshold``, clusters no model explains (``fit_report.json``), and floor cells
   of the search box that fewer than ``rescan.region_min_views`` views saw well;
2. **next best views** for them (:func:`fitngp.cell.scan.nbv.choose_views`), written to
   ``rescan/round_N.json`` before anything moves;
3. **capture** along the tour planned and checked as the scan is (:func:`~fitngp.cell.scan.nbv.plan_rescan`,
   :func:`~fitngp.cell.scan.run_scan` into the same ``scan/`` dataset, view indices ``10000·N + k``);
4. **update the field locally**: the new frames' poses refined against the field, the local fields
   at the targets retrained on old and new rays (:func:`fitngp.fitting.field.update.update_local_fields`);
5. **refit** the proposals at the targets only; every other object keeps its pose. Confidence is
   read again for all, poses.json and fit_report.json record before and after.

The round's progress in ``rescan/state.json`` makes it resumable like the scan: a stop during the
capture resumes at the next view of the same tour, an interrupted update or refit reruns from the
saved field. No new round starts after ``rescan.budget_s`` seconds.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from fitngp.io import atomic_write_json


def _read(path: Path, default: Any) -> Any:
    return json.loads(path.read_text(encoding="utf-8")) if path.is_file() else default


def find_targets(cfg: Any, results: list, models: list, dataset: Any, poses: np.ndarray, fit_report: dict,
                 search_box: list | None, table_z: float) -> tuple[list, list]:
    """(targets, unsure results): what is worth another look, and why (module doc, step 1)."""
    from fitngp.cell.scan.nbv import Target, sphere_target
    from fitngp.fitting.confidence import object_coverage, region_coverage

    rc, fc = cfg.rescan, cfg.fit
    intr = [f.intrinsics for f in dataset.frames]
    targets: list[Target] = []
    unsure = sorted((r for r in results if r.confidence is not None and r.confidence < rc.confidence_threshold),
                    key=lambda r: r.confidence)  # the least sure first: they get views first
    for r in unsure:
        cov = object_coverage(models[r.model_index], r.base_T_obj, poses, intr, fc, table_z)
        d = cov.deficits()
        if d.sum() <= 1e-6:  # seen from every side already: views of its weakest sides all the same
            d = cov.weights * 0.5
        targets.append(Target(r.name, f"confidence {r.confidence:.2f}", r.base_T_obj[:3, 3].copy(), cov.points,
                              cov.normals, d, cov.need))
    if rc.unexplained:
        for k, u in enumerate(fit_report.get("unexplained", [])):
            c = np.asarray(u["centre_m"], float)
            targets.append(sphere_target(f"unexplained_{k + 1}", "a cluster no model explains", c, 0.01, table_z))
    if rc.region_min_views > 0 and search_box is not None and rc.max_regions > 0:
        lo, hi = np.asarray(search_box[0], float), np.asarray(search_box[1], float)
        P, good = region_coverage(lo, hi, poses, intr, fc, rc.region_cell_m)
        bad = np.nonzero(good < rc.region_min_views)[0]
        for k in bad[np.argsort(good[bad])][: rc.max_regions]:
            t = sphere_target(f"region_{k}", f"floor seen well by {int(good[k])} views", P[k], rc.region_cell_m / 2,
                              table_z)
            targets.append(t)
    return targets, unsure


def _frames_of(dataset: Any, views: set[int]) -> list[int]:
    return [i for i, f in enumerate(dataset.frames) if f.view_index in views]


def _box_around(centre: np.ndarray, half: float, table_z: float) -> tuple[np.ndarray, np.ndarray]:
    lo = np.array([centre[0] - half, centre[1] - half, table_z])
    hi = np.array([centre[0] + half, centre[1] + half, table_z + 2 * half])
    return lo, hi


def run_rescan(ctx: Any) -> bool:
    """The stage (module doc). True when done; False at a safe point after a stop or pause."""
    from fitngp.cell.pipeline import _sim_world, _truth_recorder
    from fitngp.cell.scan import run_scan
    from fitngp.cell.scan.nbv import choose_views, plan_rescan, views_from_json, views_to_json
    from fitngp.dataset import load_dataset
    from fitngp.fitting.catalogue import load_catalogue
    from fitngp.fitting.results import load_truth, result_from_json, write_poses_json

    cfg = ctx.config
    rc = cfg.rescan
    run = ctx.run
    if rc.rounds <= 0:
        return True
    if cfg.field.threads > 0:  # a resumed job starts here: the field stage did not set them in this process
        import torch

        torch.set_num_threads(cfg.field.threads)
    folder = run.root / "rescan"
    folder.mkdir(exist_ok=True)
    state_path = folder / "state.json"
    state = _read(state_path, {"rounds": [], "elapsed_s": 0.0, "views_added": 0, "before": None})
    catalogue = load_catalogue(cfg.resolve(cfg.objects.catalogue), cfg.fit.surface_points, cfg.fit.seed)
    models = catalogue.models
    names = [m.name for m in models]
    t_start = time.time() - float(state["elapsed_s"])

    def save_state() -> None:
        state["elapsed_s"] = round(time.time() - t_start, 2)
        atomic_write_json(state_path, state)

    if state["before"] is None:
        # the fit stage's confidence read again with this config's weights (a run fitted before a
        # recalibration, or with other weights, is judged as this one would be)
        from fitngp.dataset import load_dataset as _load
        from fitngp.fitting.field import load_field as _field
        from fitngp.fitting.workflow import assess

        ds = _load(run.scan_dir)
        found = [result_from_json(o, names) for o in _read(run.poses_path, {"objects": []})["objects"]]
        props = _read(run.proposals_path, {})
        assess(found, models, ds, _poses(_field(run.field_dir, device=cfg.field.device), ds), cfg.fit,
               props.get("table_z", cfg.cell.table_z), {})
        write_poses_json(run.poses_path, found, {m.name: m for m in models})
    poses_doc = _read(run.poses_path, {"objects": []})
    if state["before"] is None:  # what the fit stage left, for the record
        state["before"] = {o["name"]: {"confidence": o.get("confidence"), "error": o.get("error"),
                                       "model": o["model"], "position_m": o.get("position_m")}
                           for o in poses_doc["objects"]}
        save_state()
    for rno in range(1, rc.rounds + 1):
        entry = state["rounds"][rno - 1] if len(state["rounds"]) >= rno else None
        if entry is not None and entry.get("refit"):
            continue
        if entry is None and time.time() - t_start > rc.budget_s:
            ctx.log(f"rescan: {rc.budget_s:g} s spent (rescan.budget_s); no round {rno}")
            break
        if entry is None and state["views_added"] >= rc.max_total_views:
            ctx.log(f"rescan: {state['views_added']} views added (rescan.max_total_views); no round {rno}")
            break
        dataset = load_dataset(run.scan_dir)
        from fitngp.fitting.field import load_field

        fld = load_field(run.field_dir, device=cfg.field.device)
        poses = _poses(fld, dataset)
        results = [result_from_json(o, names) for o in _read(run.poses_path, {"objects": []})["objects"]]
        fit_report = _read(run.root / "fit_report.json", {})
        props = _read(run.proposals_path, {})
        table_z = float(props.get("table_z", cfg.cell.table_z))
        if entry is None:
            targets, unsure = find_targets(cfg, results, models, dataset, poses, fit_report,
                                           props.get("search_box"), table_z)
            if not targets:
                ctx.log(f"rescan: every object is confident (≥ {rc.confidence_threshold:g}) and every part of the "
                        "search box was seen well: nothing to look at again")
                break
            cap = min(rc.max_views, rc.max_total_views - state["views_added"])
            pick = choose_views(_with_max_views(cfg, cap), targets, ctx.camera.intrinsics(), rno)
            if not pick.views:
                ctx.log(f"rescan: no reachable view adds to what the scan saw of {', '.join(t.name for t in targets)}",
                        "warning")
                break
            entry = {"round": rno, "targets": [{"name": t.name, "reason": t.reason, "centre_m": t.centre.tolist(),
                                                "views": pick.per_target[t.name]} for t in targets],
                     "unsure": [r.name for r in unsure], "views": views_to_json(pick.views),
                     "candidates": pick.candidates, "reachable": pick.reachable}
            state["rounds"].append(entry)
            save_state()
            atomic_write_json(folder / f"round_{rno}.json", entry)
        views = views_from_json(entry["views"])
        n_obj = len(entry["unsure"])
        what = (f"rescanning {n_obj} object{'s' if n_obj != 1 else ''}" if n_obj else "rescanning")
        extra = len(entry["targets"]) - n_obj
        label = f"round {rno}: {what}{f' and {extra} other place(s)' if extra else ''}: {len(views)} views"
        if not entry.get("captured"):
            ctx.log(label + " (" + "; ".join(f"{t['name']}: {t['reason']}" for t in entry["targets"]) + ")")
            if not _capture(ctx, views, label, run_scan, plan_rescan, _truth_recorder, _sim_world, rno):
                save_state()
                return False
            dataset = load_dataset(run.scan_dir)
            entry["captured"] = True
            entry["views_captured"] = len(_frames_of(dataset, {v.index for v in views}))  # the checks may drop some
            state["views_added"] += entry["views_captured"]
            save_state()
        if not entry.get("updated"):
            ctx.progress(0, 2, f"{label}: updating the field locally")
            from fitngp.fitting.field.update import update_local_fields

            centres = [np.asarray(t["centre_m"], float) for t in entry["targets"]]
            boxes = [_box_around(c, 0.02, table_z) for c in centres]
            new = _frames_of(dataset, {v.index for v in views})
            rep = update_local_fields(fld, dataset, boxes, centres, cfg.field, run.field_dir, new,
                                      should_stop=ctx.should_stop)
            if rep.get("stopped"):
                save_state()
                return False
            entry["field"] = {"poses": rep["poses"], "boxes": [{k: b.get(k) for k in ("seconds", "steps", "rays")}
                                                               for b in rep["boxes"]]}
            entry["updated"] = True
            save_state()
        ctx.progress(1, 2, f"{label}: refitting")
        before = {r.name: r for r in results}
        refit = _refit(ctx, cfg, catalogue, results, entry, run, table_z)
        if refit is None:
            save_state()
            return False
        results = refit
        entry["after"] = {r.name: r.confidence for r in results}
        entry["refit"] = True
        save_state()
        ctx.log(f"round {rno}: " + ", ".join(
            f"{r.name} {before[r.name].confidence if r.name in before else '-'} → {r.confidence}"
            for r in results if r.name in entry["unsure"] or r.name not in before))
    _write_record(run, state, names, models, load_truth, result_from_json, write_poses_json)
    from fitngp.cell.report import write_report

    write_report(run, cfg)
    return True


def _with_max_views(cfg: Any, cap: int) -> Any:
    from dataclasses import replace

    return replace(cfg, rescan=replace(cfg.rescan, max_views=max(1, cap)))


def _poses(fld: Any, dataset: Any) -> np.ndarray:
    P = getattr(fld, "refined_poses", None)
    if P is None or len(P) != len(dataset):
        P = dataset.poses()
        old = getattr(fld, "refined_poses", None)
        if old is not None and len(old) < len(P):
            P[: len(old)] = old  # the new frames are last (view indices ≥ 10000)
    return np.asarray(P, float)


def _capture(ctx: Any, views: list, label: str, run_scan: Any, plan_rescan: Any, truth_recorder: Any,
             sim_world: Any, rno: int) -> bool:
    """Capture the round's views into scan/ (resumes: the views on disk are skipped)."""
    from fitngp.dataset import DatasetWriter

    scan_dir = ctx.run.scan_dir
    have = DatasetWriter(scan_dir, ctx.camera.intrinsics()).captured_views()
    plan = plan_rescan(ctx.config, views, ctx.arm.joint_positions(), skip_views=have)
    for s in plan.skipped:
        ctx.log(f"rescan view {s.index} skipped: {s.reason}", "warning")
    ctx.log(f"{label}: {plan.summary()}")

    def progress(k: int, n: int, view_index: int | None = None, message: str = "") -> None:
        image = None
        if view_index is not None and message.startswith("captured"):
            image = str(scan_dir / "images" / f"frame_{view_index:04d}.png")
        ctx.progress(k, n, f"{label} — {message}", image, view_index=view_index)

    world = sim_world(ctx)
    try:
        result = run_scan(ctx.arm, ctx.camera, plan, scan_dir, progress=progress, should_stop=ctx.should_stop,
                          on_frame=truth_recorder(ctx), before_view=getattr(world, "begin_view", None),
                          meta_key=f"rescan_{rno}")
    finally:
        if world is not None and hasattr(world, "view_index"):
            world.view_index = None
    return bool(result.complete)


def _refit(ctx: Any, cfg: Any, catalogue: Any, results: list, entry: dict, run: Any, table_z: float) -> list | None:
    """Refit the proposals at the round's targets; every other result is kept as it was. Returns the
    merged results with their confidence read again (None: stopped)."""
    from fitngp.cell.pipeline import StageStopped
    from fitngp.dataset import load_dataset
    from fitngp.fitting.field import load_field
    from fitngp.fitting.results import load_truth, renumber, write_poses_json
    from fitngp.fitting.spin_views import PosedViews
    from fitngp.fitting.workflow import assess, fit, propose, score

    fc = cfg.fit
    models = catalogue.models
    fld = load_field(run.field_dir, device=cfg.field.device)
    dataset = load_dataset(run.scan_dir)
    found = propose(fld, fc, cfg.scan.centre, table_z)
    centres = [np.asarray(t["centre_m"], float) for t in entry["targets"]]
    near = [p for p in found.proposals if min(np.linalg.norm(p.centre[:2] - c[:2]) for c in centres) < 0.015]
    unsure = set(entry["unsure"])
    keep = [r for r in results if r.name not in unsure]
    views = PosedViews.from_dataset(dataset, fld.refined_poses) if fc.spin_views else None

    def progress(phase: str, frac: float) -> None:
        if ctx.should_stop():
            raise StageStopped(f"the rescan's refit stopped at {phase}")

    new: list = []
    report: dict[str, Any] = {}
    if near:
        try:
            new, report = fit(fld, catalogue, near, fc, found.table_z, views=views, progress=progress)
        except StageStopped:
            return None
    # a refit result where a confident object is already: that one stands
    new = [r for r in new if all(np.linalg.norm(r.base_T_obj[:3, 3] - k.base_T_obj[:3, 3])
                                 > 0.5 * min(models[r.model_index].diameter, models[k.model_index].diameter)
                                 for k in keep)]
    dropped = [r for r in results if r.name in unsure]
    # an unsure object whose place the refit left empty keeps its pose: a rescan never loses one
    lost = [r for r in dropped if all(np.linalg.norm(r.base_T_obj[:3, 3] - n.base_T_obj[:3, 3]) > 0.01 for n in new)]
    merged = renumber(keep + new + lost)
    fit_report = _read(run.root / "fit_report.json", {})
    assess(merged, models, dataset, fld.refined_poses, fc, found.table_z, fit_report)
    truth_path = run.scan_dir / "truth.json"
    if truth_path.is_file():
        for r in merged:
            r.error = None  # scored again below: a result that matches no true object has none
        score(merged, load_truth(truth_path)[0], fit_report, {m.name: m for m in models})
    fit_report["unexplained"] = [u for u in fit_report.get("unexplained", [])
                                 if min(np.linalg.norm(np.asarray(u["centre_m"])[:2] - c[:2]) for c in centres) > 0.015
                                 ] + report.get("unexplained", [])
    fit_report.setdefault("rescan_rounds", []).append(
        {"round": entry["round"], "refit_proposals": len(near), "refit_results": len(new),
         "kept": [r.name for r in keep], "not_refitted": [r.name for r in lost]})
    atomic_write_json(run.root / "fit_report.json", fit_report)
    write_poses_json(run.poses_path, merged, {m.name: m for m in models})
    return merged


def _write_record(run: Any, state: dict, names: list, models: list, load_truth: Any, result_from_json: Any,
                  write_poses_json: Any) -> None:
    """poses.json's ``rescan`` record: per object its confidence (and error, in sim) before and the
    views added for it; per job the rounds and views added."""
    results = [result_from_json(o, names) for o in _read(run.poses_path, {"objects": []})["objects"]]
    before = state.get("before") or {}
    per_view: dict[str, int] = {}
    for e in state["rounds"]:
        for t in e["targets"]:
            per_view[t["name"]] = per_view.get(t["name"], 0) + len(t["views"])
    for r in results:
        b = _match_before(r, before)
        r.extra = {"rescan": {"confidence_before": None if b is None else b.get("confidence"),
                              "error_before": None if b is None else b.get("error"),
                              "views_added": per_view.get(b["name"], 0) if b is not None else 0}}
    write_poses_json(run.poses_path, results, {m.name: m for m in models},
                     extra={"rescan": {"rounds": len(state["rounds"]), "views_added": state["views_added"],
                                       "seconds": state.get("elapsed_s"),
                                       "targets": [[t["name"] for t in e["targets"]] for e in state["rounds"]]}})


def _match_before(r: Any, before: dict) -> dict | None:
    """The fit stage's object at this result's place (names may have been renumbered)."""
    best, dist = None, 0.01
    for name, b in before.items():
        p = b.get("position_m")
        if p is None:
            continue
        d = float(np.linalg.norm(np.asarray(p) - r.base_T_obj[:3, 3]))
        if d < dist:
            best, dist = {**b, "name": name}, d
    return best
