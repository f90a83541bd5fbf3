"""The job's stages as plain functions on a run folder: scan → field → propose → fit (+ report).

Each stage reads only what the previous one wrote in the run folder, so any stage can be rerun
alone on saved data, and a resumed stage continues from what is on disk (the scan skips the
views already captured, the field continues from its checkpoint).

A stage is ``fn(ctx: StageContext) -> bool``: True when it finished its work, False when it
returned early at a safe point because ``ctx.should_stop()`` said so (pause, stop, abort).
Driver faults propagate as the typed exceptions of :mod:`fitngp.drivers.base`; the
:class:`~fitngp.cell.cell.Cell` applies the fault policy. The real implementations import the
scan, field and fit packages lazily, so the cell imports with none of them present (tests
replace stages with small fakes through :class:`Pipeline`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fitngp.cell.machine import Stage
from fitngp.cell.progress import Channel
from fitngp.cell.runs import RunFolder
from fitngp.io import atomic_write_json


@dataclass
class StageContext:
    """What a stage gets: the config, the run folder, the drivers and the cell's channel."""

    config: Any
    run: RunFolder
    arm: Any
    camera: Any
    gripper: Any
    channel: Channel
    stage: Stage
    should_stop: Callable[[], bool] = lambda: False
    sim_world: Any = None
    """The simulated world when the drivers are simulated (ground truth), else None."""
    state: dict[str, Any] = field(default_factory=dict)

    def progress(self, k: int = 0, n: int = 0, message: str = "", image: str | None = None, **metrics: Any) -> None:
        self.channel.progress(self.stage.value, k, n, message, image, **metrics)

    def log(self, message: str, level: str = "info") -> None:
        self.channel.log(message, level)


StageFn = Callable[[StageContext], bool]


# ---------------------------------------------------------------------------------------------
# helpers shared by the real stages


def _call_progress_adapter(ctx: StageContext) -> Callable[..., None]:
    """A progress callback accepting the shapes the parts use: a Progress-like object, a dict,
    or ``(k, n, **metrics)``; forwards to the channel under the stage's name."""

    def cb(*args: Any, **kw: Any) -> None:
        if len(args) == 1 and not kw and not isinstance(args[0], (int, float)):
            obj = args[0]
            d = dict(obj) if isinstance(obj, dict) else {k: getattr(obj, k) for k in dir(obj)
                                                          if not k.startswith("_") and not callable(getattr(obj, k))}
            k = int(d.pop("k", d.pop("step", d.pop("done", 0))) or 0)
            n = int(d.pop("n", d.pop("total", 0)) or 0)
            message = str(d.pop("message", "") or "")
            image = d.pop("image", None)
            d.pop("stage", None)
            d.pop("eta_s", None)
            d.pop("time", None)
            d.pop("fraction", None)
            metrics = d.pop("metrics", None) or {}
            metrics.update({k2: v for k2, v in d.items() if isinstance(v, (int, float, str)) and v is not None})
            ctx.progress(k, n, message, None if image is None else str(image), **metrics)
            return
        k = int(args[0]) if len(args) > 0 else int(kw.pop("k", 0))
        n = int(args[1]) if len(args) > 1 else int(kw.pop("n", 0))
        message = str(args[2]) if len(args) > 2 else str(kw.pop("message", ""))
        image = kw.pop("image", None)
        ctx.progress(k, n, message, None if image is None else str(image), **kw)

    return cb


def _sim_world(ctx: StageContext) -> Any:
    if ctx.sim_world is not None:
        return ctx.sim_world
    for dev in (ctx.arm, ctx.camera):
        w = getattr(dev, "world", None)
        if w is not None:
            return w
    return None


# ---------------------------------------------------------------------------------------------
# the real stages


def connect_stage(ctx: StageContext) -> bool:
    """Connect the arm, the camera and the gripper (whatever is not connected yet)."""
    for name, dev in (("arm", ctx.arm), ("camera", ctx.camera), ("gripper", ctx.gripper)):
        if dev is None:
            continue
        if not getattr(dev, "is_connected", False):
            ctx.log(f"connecting the {name}")
            dev.connect()
            if name == "gripper" and hasattr(dev, "activate"):
                dev.activate()
    return True


def scan_stage(ctx: StageContext) -> bool:
    """Plan the scan from the arm's ACTUAL joints (re-planned on every start and resume, leaving
    out the views already on disk) and run it; the dataset is written view by view."""
    from fitngp.cell.scan import plan_scan, run_scan
    from fitngp.dataset import DatasetWriter

    cfg = ctx.config
    if ctx.gripper is not None and getattr(cfg.gripper, "open_before_scan", False):
        ctx.gripper.open()
    scan_dir = ctx.run.scan_dir
    have: set[int] = set()
    if (scan_dir / "transforms.json").is_file():
        have = DatasetWriter(scan_dir, ctx.camera.intrinsics()).captured_views()
    q_now = ctx.arm.joint_positions()
    plan = plan_scan(cfg, q_now, skip_views=have)
    if not have:
        ctx.log(plan.summary() if hasattr(plan, "summary") else f"scan of {len(plan.moves)} views planned")
    else:
        ctx.log(f"scan re-planned from the arm's joints: {len(plan.moves)} views left, {len(have)} on disk")
    for s in getattr(plan, "skipped", []) or []:
        ctx.log(f"view {s.index} skipped: {s.reason}", "warning")
    on_frame = _truth_recorder(ctx)

    def progress(k: int, n: int, view_index: int | None = None, message: str = "") -> None:
        image = None
        if view_index is not None and message.startswith("captured"):
            image = str(scan_dir / "images" / f"frame_{view_index:04d}.png")
        ctx.progress(k, n, message, image, view_index=view_index)

    result = run_scan(ctx.arm, ctx.camera, plan, scan_dir, progress=progress, should_stop=ctx.should_stop,
                      on_frame=on_frame)
    return bool(result.complete)


def _truth_recorder(ctx: StageContext) -> Callable[..., None] | None:
    """In sim: record the TRUE camera pose of each frame and the scene into scan/truth.json."""
    world = _sim_world(ctx)
    if world is None or getattr(world, "scene", None) is None:
        return None
    from fitngp.sim.truth import TruthWriter

    writer = TruthWriter(ctx.run.scan_dir, world.scene, sim={"truth": world.truth.as_dict()})

    def on_frame(view_index: int, frame: Any, base_T_cam: Any) -> None:
        true = frame.info.get("base_T_cam_true") if getattr(frame, "info", None) else None
        if true is not None:
            writer.add(view_index, true)

    writer.flush()
    return on_frame


def field_stage(ctx: StageContext) -> bool:
    """Train the field on the scan; continues from the checkpoint in field/ when there is one
    (elapsed time and steps count toward the budgets)."""
    from fitngp.dataset import load_dataset
    from fitngp.fitting.field import train_field

    dataset = load_dataset(ctx.run.scan_dir)
    cfg = ctx.config.field
    resume = (ctx.run.field_dir / "field.pt").is_file()
    ctx.log(f"{'continuing' if resume else 'training'} the field on {len(dataset)} views "
            f"(budget {cfg.budget_s:g} s, {cfg.max_steps} steps)")

    def progress(p: Any) -> None:
        # training ends on whichever budget comes first: show the larger fraction of the two
        elapsed, step = float(getattr(p, "elapsed", 0.0)), int(getattr(p, "step", 0))
        frac = min(1.0, max(elapsed / cfg.budget_s, step / cfg.max_steps))
        metrics = {"step": step, "loss": getattr(p, "loss", None), "psnr": getattr(p, "psnr", None),
                   "occupied": getattr(p, "occupied", None)}
        ctx.progress(int(round(1000 * frac)), 1000, str(getattr(p, "phase", "")),
                     **{k: v for k, v in metrics.items() if v is not None})

    _field, report = train_field(dataset, cfg, ctx.run.field_dir, progress=progress, should_stop=ctx.should_stop,
                                 resume=resume)
    rep = report if isinstance(report, dict) else dict(getattr(report, "__dict__", {}))
    ctx.state["field_report"] = rep
    stopped = rep.get("stopped_by") == "stopped"
    if not stopped:
        psnr = rep.get("held_out_psnr")
        ctx.log(f"field trained: {rep.get('steps')} steps in {rep.get('elapsed_s')} s"
                + (f", held-out PSNR {psnr:.2f} dB" if isinstance(psnr, (int, float)) else ""))
    return not stopped


def propose_stage(ctx: StageContext) -> bool:
    """Find where the objects are from the field's density: occupied clusters above the table
    plane in the fit's search box (no learned detector), as ``fitngp fit`` does. Writes
    proposals.json."""
    import torch

    from fitngp.fitting.field import load_field
    from fitngp.fitting.fit_commands import search_box
    from fitngp.fitting.fitness import beta_length
    from fitngp.fitting.proposals import estimate_table_z, propose_from_density

    cfg = ctx.config
    fc = cfg.fit
    fld = load_field(ctx.run.field_dir, device=cfg.field.device)
    known = getattr(fld, "table_z", None)  # a trained field knows its table plane
    table_z = float(known) if known is not None else float(cfg.cell.table_z)
    if fc.table_from_density and known is None:
        c = np.asarray(cfg.scan.centre, float)
        est = estimate_table_z(fld, [c[0] - 0.05, c[1] - 0.05, table_z - 0.02],
                               [c[0] + 0.05, c[1] + 0.05, table_z + 0.02], 0.0005, beta_length(fc))
        table_z = est if est is not None else table_z
    lo, hi = search_box(fld, cfg, table_z)
    ctx.progress(0, 1, "baking the density")
    with torch.no_grad():
        proposals, small = propose_from_density(fld, lo, hi, table_z, voxel=fc.proposal_voxel_m,
                                                beta_len=beta_length(fc), occupied=fc.proposal_occupancy,
                                                clearance=fc.table_clearance_m, min_volume_mm3=fc.min_cluster_mm3)
    atomic_write_json(ctx.run.proposals_path, {
        "table_z": table_z, "search_box": [lo.tolist(), hi.tolist()],
        "proposals": [p.to_json() for p in proposals], "specks": [p.to_json() for p in small]})
    ctx.progress(1, 1, f"{len(proposals)} clusters")
    ctx.log(f"{len(proposals)} object proposals above the table at z = {1000 * table_z:.1f} mm"
            + (f" ({len(small)} specks ignored)" if small else ""))
    return True


def fit_stage(ctx: StageContext) -> bool:
    """Fit the catalogue's models at the proposals; write poses.json (with the error of every
    object against the truth in sim), fit_report.json, the overlays and the report."""
    import torch

    from fitngp.cell.report import write_report
    from fitngp.fitting.catalogue import load_catalogue
    from fitngp.fitting.field import load_field
    from fitngp.fitting.optimise import fit_objects
    from fitngp.fitting.proposals import Proposal
    from fitngp.fitting.results import write_poses_json

    cfg = ctx.config
    fc = cfg.fit
    fld = load_field(ctx.run.field_dir, device=cfg.field.device)
    doc = json.loads(ctx.run.proposals_path.read_text(encoding="utf-8"))
    proposals = [Proposal(centre=np.asarray(p["centre_m"], float), extent=np.asarray(p["extent_m"], float),
                          volume_mm3=float(p.get("volume_mm3", 0.0)), source=p.get("source", "density"),
                          label=int(p.get("label", 0)))
                 for p in doc["proposals"]]
    catalogue = load_catalogue(cfg.resolve(cfg.objects.catalogue), fc.surface_points, fc.seed)
    models = {m.name: m for m in catalogue.models}
    t0 = time.time()
    report: dict[str, Any] = {}

    def progress(phase: str = "", frac: float = 0.0, *args: Any, **kw: Any) -> None:
        try:
            f = min(max(float(frac), 0.0), 1.0)
        except (TypeError, ValueError):
            f = 0.0
        ctx.progress(int(round(1000 * f)), 1000, str(phase), proposals=len(proposals))

    views = dataset = None
    if fc.spin_views:
        from fitngp.dataset import load_dataset
        from fitngp.fitting.spin_views import PosedViews

        dataset = load_dataset(ctx.run.scan_dir)
        views = PosedViews.from_dataset(dataset, getattr(fld, "refined_poses", None))
    with torch.no_grad():
        results = fit_objects(fld, catalogue, proposals, fc, progress=progress, table_z=doc.get("table_z"),
                              report=report, views=views)
    truth_path = ctx.run.scan_dir / "truth.json"
    if truth_path.is_file():
        score_against_truth(results, truth_path, report, models)
    write_poses_json(ctx.run.poses_path, results, models)
    ctx.log(f"fitted {len(results)} objects at {len(proposals)} proposals in {time.time() - t0:.1f} s")
    for r in results:
        e = r.error or {}
        err = (f"  error {e['translation_mm']:.2f} mm {e['rotation_deg']:.2f}°" if "translation_mm" in e else "")
        spin = ("  (spin about its axis not observable)" if r.spin_observable is False
                else f"  (spin from the {r.spin_from})" if r.spin_from else "")
        ctx.log(f"  {r.name}: fitness {r.fitness:.3f} margin {r.margin:.3f}{err}{spin}")
    for u in report.get("unexplained", []):
        ctx.log(f"  unexplained cluster at {[round(1000 * v, 1) for v in u['centre_m']]} mm "
                f"(best {u['best_model']} fitness {u['best_fitness']})", "warning")
    if results and fc.overlay_views > 0:
        try:
            report["overlays"] = [str(p) for p in _overlays(ctx, results, models, catalogue, dataset)]
        except Exception as e:  # overlays are for people: never fail the job over them
            ctx.log(f"overlays not written: {type(e).__name__}: {e}", "warning")
    atomic_write_json(ctx.run.root / "fit_report.json", report)
    write_report(ctx.run, cfg)
    ctx.channel.progress("report", 1, 1, "report.md written")
    return True


def _overlays(ctx: StageContext, results: list, models: dict, catalogue: Any, dataset: Any = None) -> list[Path]:
    """The fit's silhouette overlays over a few captured views (the most top-down one first);
    ``dataset``: the scan, when the fit stage already loaded it."""
    from fitngp.dataset import load_dataset

    if dataset is None:
        dataset = load_dataset(ctx.run.scan_dir)
    try:
        from fitngp.fitting.overlay import write_overlays
    except ImportError:  # the fit's overlays are not built: surface samples, drawn here
        from fitngp.cell.report import write_overlays as points_overlays

        return points_overlays(ctx.run, catalogue, results)
    n = len(dataset)
    ref = int(np.argmax([f.base_T_cam[2, 3] for f in dataset.frames]))
    views = sorted({ref, *[int(round(k)) for k in np.linspace(0, n - 1, max(ctx.config.fit.overlay_views - 1, 1))]})
    return write_overlays(ctx.run.overlays_dir, dataset, results, models, views)


def score_against_truth(results: list, truth_path: Path, report: dict, models: dict) -> None:
    """Errors of every result matched to a true object (``r.error``: translation mm, symmetry-aware
    rotation deg), and the summary in ``report["truth"]`` — the fit's own scoring (``fitngp fit
    --truth``), plus the names of the objects missed and the results matching nothing."""
    from fitngp.fitting.results import load_truth

    truth, _doc = load_truth(truth_path)
    for t in truth:  # a model whose mesh file is not canonical: its truth is in the file's frame
        m = models.get(t.model)
        F = getattr(m, "file_T_model", None)
        if F is not None and not np.array_equal(F, np.eye(4)):
            t.base_T_obj = m.from_file_frame(t.base_T_obj)
            t.symmetry = m.symmetry
    try:
        from fitngp.fitting.fit_commands import _score
    except ImportError:
        _score = None
    if _score is not None:
        _score(results, truth, report, models)
    else:
        report["truth"] = attach_errors(results, truth_path, None)
    per = report["truth"].get("per_object", [])
    report["truth"].setdefault("matched", sum(1 for p in per if p.get("found")))
    report["truth"]["missed"] = [p["truth"] for p in per if not p.get("found")]
    matched = {p.get("found") for p in per if p.get("found")}
    report["truth"]["phantom_names"] = [r.name for r in results if r.name not in matched]


def attach_errors(results: list, truth_path: Path, catalogue: Any) -> dict[str, Any]:
    """Set ``r.error`` (translation mm, symmetry-aware rotation deg) on every result matched to a
    truth object (same model, nearest centre); returns a summary with the missed objects."""
    from fitngp.fitting.metrics import match_to_truth, rotation_error_deg, translation_error_mm
    from fitngp.fitting.results import load_truth

    truth, _doc = load_truth(truth_path)
    pairs = match_to_truth([(r.model, r.base_T_obj) for r in results], [(t.model, t.base_T_obj) for t in truth])
    missed = []
    for ti, ri in pairs:
        t = truth[ti]
        if ri is None:
            missed.append(t.name)
            continue
        r = results[ri]
        r.error = {"translation_mm": round(translation_error_mm(r.base_T_obj, t.base_T_obj), 4),
                   "rotation_deg": round(rotation_error_deg(r.base_T_obj, t.base_T_obj, t.symmetry), 4),
                   "truth": t.name}
    matched = {ri for _, ri in pairs if ri is not None}
    phantoms = [results[i].name for i in range(len(results)) if i not in matched]
    errs = [r.error for r in results if r.error]
    return {"objects": len(truth), "found": len(errs), "missed": missed, "phantom_names": phantoms,
            "max_translation_mm": max((e["translation_mm"] for e in errs), default=None),
            "max_rotation_deg": max((e["rotation_deg"] for e in errs), default=None)}


def _plain(o: Any) -> Any:
    if isinstance(o, dict):
        return o
    for name in ("to_dict", "as_dict", "to_json"):
        fn = getattr(o, name, None)
        if callable(fn):
            return fn()
    import dataclasses

    if dataclasses.is_dataclass(o):
        return dataclasses.asdict(o)
    return o


DEFAULT_STAGES: dict[Stage, StageFn] = {
    Stage.CONNECT: connect_stage,
    Stage.SCAN: scan_stage,
    Stage.FIELD: field_stage,
    Stage.PROPOSE: propose_stage,
    Stage.FIT: fit_stage,
}


def calibrate_stage(ctx: StageContext) -> bool:
    from fitngp.cell import calibrate

    fn = getattr(calibrate, "run_calibration", None) or getattr(calibrate, "calibrate", None)
    if fn is None:
        raise RuntimeError("the calibration flow is not built (fitngp.cell.calibrate)")
    out = fn(ctx)
    return True if out is None else bool(getattr(out, "complete", out))


DEFAULT_STAGES[Stage.CALIBRATE] = calibrate_stage


@dataclass
class Pipeline:
    """The stage functions the cell runs; replace entries to test the machinery with fakes."""

    stages: dict[Stage, StageFn] = field(default_factory=lambda: dict(DEFAULT_STAGES))

    def __getitem__(self, stage: Stage) -> StageFn:
        return self.stages[stage]


def run_dir_for(path: str | Path) -> RunFolder:
    return RunFolder.open(path)
