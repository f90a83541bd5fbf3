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
    """Plan the scan from the arm's ACTUAL joints (re-planned on every start and resume) and run it;
    the scan writes the dataset incrementally and skips the views already on disk."""
    from fitngp.cell import scan as scanpkg

    cfg = ctx.config
    gripper_cfg = getattr(cfg, "gripper", None)
    if ctx.gripper is not None and getattr(gripper_cfg, "open_before_scan", False):
        ctx.gripper.open()
    q_now = ctx.arm.joint_positions()
    plan = scanpkg.plan_scan(cfg, q_now) if hasattr(scanpkg, "plan_scan") else None
    if plan is None:
        raise RuntimeError("the scan planner is not built (fitngp.cell.scan.plan_scan)")
    _write_truth(ctx)
    result = scanpkg.run_scan(ctx.arm, ctx.camera, plan, ctx.run.scan_dir,
                              progress=_call_progress_adapter(ctx), should_stop=ctx.should_stop)
    complete = getattr(result, "complete", None)
    if complete is None:
        from fitngp.dataset import load_dataset

        n_planned = len(getattr(plan, "views", getattr(plan, "viewpoints", [])) or [])
        n_have = len(load_dataset(ctx.run.scan_dir)) if (ctx.run.scan_dir / "transforms.json").is_file() else 0
        complete = n_have >= n_planned if n_planned else not ctx.should_stop()
    return bool(complete)


def _write_truth(ctx: StageContext) -> None:
    """In sim: the ground truth of the scene next to the dataset (scan/truth.json)."""
    world = _sim_world(ctx)
    if world is None or (ctx.run.scan_dir / "truth.json").is_file():
        return
    try:
        from fitngp.sim import truth as simtruth
    except ImportError:
        return
    ctx.run.scan_dir.mkdir(parents=True, exist_ok=True)
    for name in ("write_scene_truth", "write_truth"):
        fn = getattr(simtruth, name, None)
        if fn is not None:
            try:
                fn(world, ctx.run.scan_dir)
            except TypeError:
                fn(world.scene, ctx.run.scan_dir)
            return


def field_stage(ctx: StageContext) -> bool:
    """Train the field on the scan (continues from the checkpoint in field/ when there is one)."""
    from fitngp.dataset import load_dataset
    from fitngp.fitting.field import train_field

    dataset = load_dataset(ctx.run.scan_dir)
    ctx.log(f"training the field on {len(dataset)} views (budget {ctx.config.field.budget_s:g} s)")
    _field, report = train_field(dataset, ctx.config.field, ctx.run.field_dir,
                                 progress=_call_progress_adapter(ctx), should_stop=ctx.should_stop)
    rep = report if isinstance(report, dict) else getattr(report, "__dict__", {})
    try:
        atomic_write_json(ctx.run.field_dir / "cell_report.json", rep)
    except TypeError:
        pass
    ctx.state["field_report"] = rep
    stopped = rep.get("stopped", rep.get("interrupted"))
    if stopped is None:
        stopped = ctx.should_stop()
    return not stopped


def propose_stage(ctx: StageContext) -> bool:
    """Find where the objects are from the field's density (no learned detector)."""
    from fitngp.fitting import propose_from_density
    from fitngp.fitting.field import load_field

    fld = load_field(ctx.run.field_dir)
    proposals = propose_from_density(fld, ctx.config)
    atomic_write_json(ctx.run.proposals_path, {"proposals": [_plain(p) for p in proposals]})
    ctx.log(f"{len(proposals)} proposals")
    return True


def fit_stage(ctx: StageContext) -> bool:
    """Fit the catalogue's models, write poses.json (with errors in sim), overlays and the report."""
    from fitngp.cell.report import write_report
    from fitngp.fitting import fit_objects
    from fitngp.fitting.field import load_field

    fld = load_field(ctx.run.field_dir)
    proposals = json.loads(ctx.run.proposals_path.read_text(encoding="utf-8"))["proposals"]
    t0 = time.time()
    objects = fit_objects(fld, proposals, ctx.config, progress=_call_progress_adapter(ctx))
    poses = {"frame": "base", "units": "m", "objects": [_plain(o) for o in objects]}
    atomic_write_json(ctx.run.poses_path, poses)
    ctx.log(f"fitted {len(poses['objects'])} objects in {time.time() - t0:.1f} s")
    write_report(ctx.run, ctx.config)
    return True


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
