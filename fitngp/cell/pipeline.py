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
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

from fitngp.cell.machine import Stage
from fitngp.cell.progress import Channel
from fitngp.cell.runs import RunFolder
from fitngp.drivers.base import Arm, Camera, Gripper
from fitngp.io import atomic_write_json


@dataclass
class StageContext:
    """What a stage gets: the config, the run folder, the drivers and the cell's channel."""

    config: Any
    folder: RunFolder | None
    """The job's run folder; None for the connect stage, which runs before a job has one."""
    arm: Arm
    camera: Camera
    gripper: Gripper | None
    channel: Channel
    stage: Stage
    should_stop: Callable[[], bool] = lambda: False
    sim_world: Any = None
    """The simulated world when the drivers are simulated (ground truth), else None."""
    state: dict[str, Any] = field(default_factory=dict)

    @property
    def run(self) -> RunFolder:
        """The run folder of the job this stage belongs to (every stage but connect has one)."""
        if self.folder is None:
            raise RuntimeError(f"the {self.stage.value} stage needs a run folder and runs outside a job")
        return self.folder

    def progress(self, k: int = 0, n: int = 0, message: str = "", image: str | None = None, **metrics: Any) -> None:
        self.channel.progress(self.stage.value, k, n, message, image, **metrics)

    def log(self, message: str, level: str = "info") -> None:
        self.channel.log(message, level)


StageFn = Callable[[StageContext], bool]


# ---------------------------------------------------------------------------------------------
# helpers shared by the real stages


class StageStopped(Exception):
    """Raised inside a stage's progress callback when ``ctx.should_stop()`` says so, to end work
    that has no safe point of its own (the fit's batch) at its next progress report."""


def _sim_world(ctx: StageContext) -> Any:
    if ctx.sim_world is not None:
        return ctx.sim_world
    for dev in (ctx.arm, ctx.camera):
        w = getattr(dev, "world", None)
        if w is not None:
            return w
    return None


def _injected(ctx: StageContext, name: str, now: float, what: str) -> bool:
    """Whether the simulated cell's fault ``sim.faults.<name>`` fires now (``now`` has reached it);
    each fires once per simulated world, so the same process's resume does not replay it."""
    world = _sim_world(ctx)
    faults = getattr(getattr(world, "sim", None), "faults", None)
    at = getattr(faults, name, -1)
    if faults is None or at < 0 or now < at or name in world.fired:
        return False
    world.fired.add(name)
    ctx.log(f"injected fault sim.faults.{name} = {at}: {what}", "warning")
    return True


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
    if ctx.gripper is not None and cfg.gripper.open_before_scan:
        ctx.gripper.open()
    scan_dir = ctx.run.scan_dir
    have: set[int] = set()
    if (scan_dir / "transforms.json").is_file():
        have = DatasetWriter(scan_dir, ctx.camera.intrinsics()).captured_views()
    q_now = ctx.arm.joint_positions()
    plan = plan_scan(cfg, q_now, skip_views=have)
    if not have:
        ctx.log(plan.summary())
    else:
        ctx.log(f"scan re-planned from the arm's joints: {len(plan.moves)} views left, {len(have)} on disk")
    for s in plan.skipped:
        ctx.log(f"view {s.index} skipped: {s.reason}", "warning")
    on_frame = _truth_recorder(ctx)

    def progress(k: int, n: int, view_index: int | None = None, message: str = "") -> None:
        image = None
        if view_index is not None and message.startswith("captured"):
            image = str(scan_dir / "images" / f"frame_{view_index:04d}.png")
        ctx.progress(k, n, message, image, view_index=view_index)

    world = _sim_world(ctx)
    # field.stream: the field trains while the scan runs, on each view as it lands (a fresh scan
    # only: a resumed one, or a field already begun, train after the scan as usual)
    stream = (FieldStream.start(ctx, len(plan.moves))
              if cfg.field.stream and not have and plan.moves and not (ctx.run.field_dir / "field.pt").exists()
              else None)
    complete = False
    try:
        if stream is not None:
            def progress_and_feed(k: int, n: int, view_index: int | None = None, message: str = "") -> None:
                progress(k, n, view_index, message)
                if message.startswith("captured"):
                    stream.feed.landed()
        result = run_scan(ctx.arm, ctx.camera, plan, scan_dir,
                          progress=progress if stream is None else progress_and_feed, should_stop=ctx.should_stop,
                          on_frame=on_frame, before_view=getattr(world, "begin_view", None))
        complete = bool(result.complete)
    finally:
        if world is not None and hasattr(world, "view_index"):
            world.view_index = None  # outside the scan (calibration) faults count moves again
        if stream is not None:
            stream.feed.close()
            if not complete:   # a stopped or faulted scan: the field trains after it, afresh
                stream.abandon()
    return complete


_STREAMS: dict[str, FieldStream] = {}
"""The field trainers running beside their job's scan (field.stream), by run folder."""


class FieldStream:
    """The job's field, trained in a thread while the scan runs (``field.stream``,
    :mod:`fitngp.fitting.field.stream`): started by the scan stage, fed each view as it lands,
    joined by the field stage. A trainer whose scan did not complete is stopped and its
    checkpoint removed (:meth:`abandon`), so the field stage trains afresh after a resumed scan."""

    def __init__(self, ctx: StageContext, expected: int):
        from fitngp.dataset import Dataset, load_dataset
        from fitngp.fitting.field.stream import ScanFeed

        scan_dir = ctx.run.scan_dir

        def load() -> Dataset:
            if not (scan_dir / "transforms.json").is_file():
                return Dataset(scan_dir, [], {})
            return load_dataset(scan_dir)

        self.ctx = replace(ctx, stage=Stage.FIELD)
        self.feed = ScanFeed(load, expected)
        self.stop = threading.Event()
        self.report: dict[str, Any] | None = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="field-stream", daemon=True)

    @classmethod
    def start(cls, ctx: StageContext, expected: int) -> FieldStream:
        stream = cls(ctx, expected)
        _STREAMS[str(ctx.run.root)] = stream
        ctx.log(f"field.stream: the field trains while the scan runs (from {ctx.config.field.stream_min_views} "
                f"of {expected} views)")
        stream.thread.start()
        return stream

    def _run(self) -> None:
        from fitngp.fitting.field import train_field

        ctx = self.ctx
        try:
            _field, report = train_field(self.feed.poll(), ctx.config.field, ctx.run.field_dir,
                                         progress=_field_progress(ctx),
                                         should_stop=lambda: self.stop.is_set() or ctx.should_stop(),
                                         before_checkpoint=_before_field_checkpoint(ctx),
                                         intake=self.feed.intake())
            self.report = report if isinstance(report, dict) else dict(getattr(report, "__dict__", {}))
        except BaseException as e:  # handed to the field stage, which raises it in the cell's thread
            self.error = e

    def abandon(self) -> None:
        """Stop the trainer, wait for it, and remove what it wrote (a resume trains afresh)."""
        import shutil

        self.stop.set()
        self.thread.join()
        _STREAMS.pop(str(self.ctx.run.root), None)
        shutil.rmtree(self.ctx.run.field_dir, ignore_errors=True)

    def join(self) -> dict[str, Any] | None:
        """Wait for the trainer; its report, or its error raised here."""
        self.thread.join()
        _STREAMS.pop(str(self.ctx.run.root), None)
        if self.error is not None:
            raise self.error
        return self.report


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


def _field_progress(ctx: StageContext) -> Callable[[Any], None]:
    """The field's progress callback: the bar by steps (global, then each local field), the
    metrics, and the simulated device-lost fault."""
    from fitngp.errors import ComputeDeviceLost

    cfg = ctx.config.field
    seen = {"phase": "global"}

    def progress(p: Any) -> None:
        # the step budget: the global field, then the local fields one after another (the
        # wall-clock cap, when it comes first, shows as the larger fraction)
        elapsed, step = float(getattr(p, "elapsed", 0.0)), int(getattr(p, "step", 0))
        phase = str(getattr(p, "phase", ""))
        if phase != seen["phase"]:
            seen["phase"] = phase
            if phase.startswith("local "):
                ctx.log(f"training the local field {phase.split()[1]}")
        g = 1.0 - (cfg.local_budget_fraction if cfg.local_fields else 0.0)
        by_steps = g * step / cfg.max_steps
        if phase.startswith("local ") and "/" in phase:
            i, n = (int(x) for x in phase.split()[1].split("/"))
            by_steps = g + (1 - g) * (i - 1 + min(step / cfg.local_steps, 1.0)) / max(n, 1)
        frac = min(1.0, max(elapsed / cfg.budget_s, by_steps))
        metrics: dict[str, Any] = {"step": step, "loss": getattr(p, "loss", None), "psnr": getattr(p, "psnr", None),
                   "occupied": getattr(p, "occupied", None)}
        ctx.progress(int(round(1000 * frac)), 1000, str(getattr(p, "phase", "")),
                     **{k: v for k, v in metrics.items() if v is not None and v == v})  # NaN: no loss yet
        if phase == "global" and _injected(ctx, "device_lost_at_step", step, f"device lost at step {step}"):
            raise ComputeDeviceLost(f"the compute device was lost at training step {step} (simulated)")

    return progress


def _before_field_checkpoint(ctx: StageContext) -> Callable[[int], None]:
    import errno

    def before_checkpoint(step: int) -> None:
        if _injected(ctx, "checkpoint_error_at_step", step, f"checkpoint write fails at step {step}"):
            raise OSError(errno.ENOSPC, f"no space left on device writing {ctx.run.field_dir / 'field.pt'} "
                          f"at training step {step} (simulated)")

    return before_checkpoint


def field_stage(ctx: StageContext) -> bool:
    """Train the field on the scan; continues from the checkpoint in field/ when there is one
    (elapsed time and steps count toward the budgets). With ``field.stream`` the field began
    during the scan (:class:`FieldStream`): this stage waits for it to finish."""
    from fitngp.dataset import load_dataset
    from fitngp.errors import ComputeDeviceLost
    from fitngp.fitting.field import train_field

    cfg = ctx.config.field
    stream = _STREAMS.get(str(ctx.run.root))
    try:
        if stream is not None:
            ctx.log("waiting for the field that trains since the scan's first views (field.stream)")
            report = stream.join()
        else:
            dataset = load_dataset(ctx.run.scan_dir)
            resume = (ctx.run.field_dir / "field.pt").is_file()
            ctx.log(f"{'continuing' if resume else 'training'} the field on {len(dataset)} views "
                    f"(budget {cfg.budget_s:g} s, {cfg.max_steps} steps)")
            _field, report = train_field(dataset, cfg, ctx.run.field_dir, progress=_field_progress(ctx),
                                         should_stop=ctx.should_stop, resume=resume,
                                         before_checkpoint=_before_field_checkpoint(ctx))
    except RuntimeError as e:
        if "CUDA error" in str(e) or "device-side" in str(e):  # the GPU went away or broke mid-training
            raise ComputeDeviceLost(f"the field's device failed: {e}") from e
        raise
    rep = report if isinstance(report, dict) else dict(getattr(report, "__dict__", {}))
    ctx.state["field_report"] = rep
    stopped = rep.get("stopped_by") == "stopped"
    if stopped and stream is not None:
        # a streamed field is not resumed: the next start trains it afresh on the whole scan
        import shutil

        shutil.rmtree(ctx.run.field_dir, ignore_errors=True)
    if not stopped:
        psnr = rep.get("held_out_psnr")
        ctx.log(f"field trained: {rep.get('steps')} steps in {rep.get('elapsed_s')} s"
                + (f", held-out PSNR {psnr:.2f} dB" if isinstance(psnr, (int, float)) else "")
                + f", {100 * float(rep.get('occupied_fraction') or 0):.0f}% of the box occupied")
        if rep.get("stopped_by") == "time_cap":
            ctx.log(f"the wall-clock cap (field.budget_s {cfg.budget_s:g} s) ended training at {rep.get('steps')} "
                    f"of {cfg.max_steps} steps: the machine is slower or busier than the budget assumes", "warning")
        from fitngp.fitting.gates import field_gate_failures, raise_on

        raise_on(field_gate_failures(rep, cfg), "field")
    return not stopped


def propose_stage(ctx: StageContext) -> bool:
    """Find where the objects are from the field's density: occupied clusters above the table
    plane in the fit's search box (no learned detector), as ``fitngp fit`` does
    (:func:`fitngp.fitting.workflow.propose`). Writes proposals.json."""
    from fitngp.fitting.field import load_field
    from fitngp.fitting.workflow import propose, why_nothing_found

    cfg = ctx.config
    fld = load_field(ctx.run.field_dir, device=cfg.field.device)
    ctx.progress(0, 1, "baking the density")
    found = propose(fld, cfg.fit, cfg.scan.centre, cfg.cell.table_z)
    atomic_write_json(ctx.run.proposals_path, found.to_json())
    ctx.progress(1, 1, f"{len(found.proposals)} clusters")
    ctx.log(f"{len(found.proposals)} object proposals above the table at z = {1000 * found.table_z:.1f} mm"
            + found.ignored())
    if not found.proposals:
        ctx.log(why_nothing_found(fld, cfg.fit, found), "warning")
    return True


def fit_stage(ctx: StageContext) -> bool:
    """Fit the catalogue's models at the proposals (:func:`fitngp.fitting.workflow.fit`); write
    poses.json (with the error of every object against the truth in sim), fit_report.json, the
    overlays and the report."""
    from fitngp.cell.report import write_report
    from fitngp.dataset import load_dataset
    from fitngp.errors import ComputeDeviceLost
    from fitngp.fitting.catalogue import load_catalogue
    from fitngp.fitting.field import load_field
    from fitngp.fitting.results import load_truth, write_poses_json
    from fitngp.fitting.spin_views import PosedViews
    from fitngp.fitting.workflow import fit, proposals_from_json, score

    cfg = ctx.config
    fc = cfg.fit
    fld = load_field(ctx.run.field_dir, device=cfg.field.device)
    doc = json.loads(ctx.run.proposals_path.read_text(encoding="utf-8"))
    proposals = proposals_from_json(doc["proposals"])
    catalogue = load_catalogue(cfg.resolve(cfg.objects.catalogue), fc.surface_points, fc.seed)
    models = {m.name: m for m in catalogue.models}
    t0 = time.time()

    n_objects = max(1, len(proposals))

    def fault_at(frac: float) -> None:
        if _injected(ctx, "fit_device_lost_at", frac, f"device lost at {frac:.2f} of the fit"):
            raise ComputeDeviceLost(f"the compute device was lost at {100 * frac:.0f}% of the fit (simulated)")

    later = {"split": "split pass: the clusters where nothing was accepted, fitted again from their seeds",
             "residual": "residual pass: the matter the accepted parts leave, fitted again"}
    seen = {"phase": ""}

    def progress(phase: str, frac: float) -> None:
        # the bar counts objects (the proposals fitted together in one batch), not per mille; a
        # later pass (workflow.fit) fills it again under its own name
        frac = min(max(float(frac), 0.0), 1.0)
        if phase in later and phase != seen["phase"]:
            ctx.log(later[phase])
        seen["phase"] = phase
        ctx.progress(int(frac * n_objects), n_objects, f"{phase} pass" if phase in later else str(phase),
                     proposals=len(proposals), fraction=round(frac, 3))
        if ctx.should_stop():  # the fit's batch has no safe point of its own: end it here, write nothing
            raise StageStopped(f"the fit stopped at {phase} {100 * frac:.0f}%")
        fault_at(min(frac, 0.99))

    fault_at(0.0)
    dataset = load_dataset(ctx.run.scan_dir)
    views = PosedViews.from_dataset(dataset, getattr(fld, "refined_poses", None)) if fc.spin_views else None
    results, report = fit(fld, catalogue, proposals, fc, doc.get("table_z"), views=views, progress=progress)
    if ctx.should_stop():
        return False
    from fitngp.fitting.workflow import assess

    assess(results, catalogue.models, dataset, getattr(fld, "refined_poses", None), fc, doc.get("table_z"), report)
    fault_at(1.0)
    truth_path = ctx.run.scan_dir / "truth.json"
    if truth_path.is_file():
        score(results, load_truth(truth_path)[0], report, models)
    write_poses_json(ctx.run.poses_path, results, models)
    ctx.log(f"fitted {len(results)} objects at {len(proposals)} proposals in {time.time() - t0:.1f} s")
    for r in results:
        e = r.error or {}
        err = (f"  error {e['translation_mm']:.2f} mm {e['rotation_deg']:.2f}°" if "translation_mm" in e else "")
        spin = ("  (spin about its axis not observable)" if r.spin_observable is False
                else f"  (spin from the {r.spin_from})" if r.spin_from else "")
        conf = f" confidence {r.confidence:.2f}" if r.confidence is not None else ""
        ctx.log(f"  {r.name}: fitness {r.fitness:.3f} margin {r.margin:.3f}{conf}{err}{spin}")
    for u in report.get("unexplained", []):
        ctx.log(f"  unexplained cluster at {[round(1000 * v, 1) for v in u['centre_m']]} mm "
                f"(best {u['best_model']} fitness {u['best_fitness']})", "warning")
    if results and fc.overlay_views > 0:
        from fitngp.fitting.overlay import write_overlays
        from fitngp.fitting.workflow import overlay_views

        try:
            report["overlays"] = [str(p) for p in write_overlays(ctx.run.overlays_dir, dataset, results, models,
                                                                 overlay_views(dataset, fc.overlay_views))]
        except Exception as e:  # overlays are for people: never fail the job over them
            ctx.log(f"overlays not written: {type(e).__name__}: {e}", "warning")
    atomic_write_json(ctx.run.root / "fit_report.json", report)
    write_report(ctx.run, cfg)
    ctx.channel.progress("report", 1, 1, "report.md written")
    from fitngp.fitting.gates import fit_gate_failures, raise_on

    raise_on(fit_gate_failures(len(results), len(proposals), len(report.get("unexplained", [])), fc), "fit")
    return True


def rescan_stage(ctx: StageContext) -> bool:
    """Look again where the fit is unsure (``rescan.rounds`` rounds, off by default): next best views,
    capture, local field update, refit of the affected objects (:func:`fitngp.cell.rescan.run_rescan`)."""
    from fitngp.cell.rescan import run_rescan

    return run_rescan(ctx)


DEFAULT_STAGES: dict[Stage, StageFn] = {
    Stage.CONNECT: connect_stage,
    Stage.SCAN: scan_stage,
    Stage.FIELD: field_stage,
    Stage.PROPOSE: propose_stage,
    Stage.FIT: fit_stage,
    Stage.RESCAN: rescan_stage,
}


def calibrate_stage(ctx: StageContext) -> bool:
    """Calibrate the camera and the hand-eye (:func:`fitngp.cell.calibrate.run_calibration`)."""
    from fitngp.cell.calibrate import run_calibration

    return bool(run_calibration(ctx).complete)


DEFAULT_STAGES[Stage.CALIBRATE] = calibrate_stage


@dataclass
class Pipeline:
    """The stage functions the cell runs; replace entries to test the machinery with fakes."""

    stages: dict[Stage, StageFn] = field(default_factory=lambda: dict(DEFAULT_STAGES))

    def __getitem__(self, stage: Stage) -> StageFn:
        return self.stages[stage]

