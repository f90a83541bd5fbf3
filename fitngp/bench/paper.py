"""``fitngp bench paper``: the paper's quantitative protocol on the simulated cell.

Protocol (PAPER.md), with exact truth instead of graph paper:

- scenes ``m8_1`` … ``m8_4`` (43 instances of M8 nuts, M8x25 bolts, M8x30 hex bolts and M8x25
  socket screws), each scanned once by the simulated cell (78 views, the real scan code path);
- per scene the whole job through the cell's own stages (field with pose refinement, detector-free
  proposals, the fit); the metric is the paper's: the median relative translation and rotation
  error over all object pairs of a scene, pooled over the scenes, symmetry-aware; absolute errors
  in the base frame beside it; success rates at 2 mm / 2° and 5 mm / 5°;
- ablations on the same scans: without camera pose refinement (the field retrained), without the
  samples along the normal (same field, refit);
- the sparse-random-views curve (N random views of the 78) and the limited-coverage curve (the
  views within an angle of a random reference view), each point over several seeds.

Each case runs in its own run folder under ``OUT/work/`` and is stored in ``OUT/cases/`` as soon
as it finishes, so an interrupted benchmark continues where it stopped (rerun the same command).
"""

from __future__ import annotations

import json
import shutil
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from fitngp.bench.store import CaseStore, line_plot, machine_stamp, markdown_table, write_report

PAPER = {"all": (1.6, 3.3), "no_refine": (17.3, 49.4), "no_normals": (43.2, 70.1)}


@dataclass(frozen=True)
class Protocol:
    """What a paper benchmark runs."""

    scenes: tuple[str, ...]
    views_curve: tuple[int, ...]
    coverage_curve: tuple[float, ...]
    seeds: int
    budget_s: float
    width: int
    height: int
    curve_scene_count: int  # the curves use the first K scenes (they cost one field per point)
    max_steps: int = 0
    """0: the field's budget is ``budget_s`` of wall-clock time (the stored protocol). N > 0: a step
    budget of N global steps (and ``local_steps`` per local field) with ``budget_s`` as a cap, so a
    case is the same on any machine and however many run beside it."""
    local_steps: int = 0


FULL = Protocol(("m8_1", "m8_2", "m8_3", "m8_4"), (10, 20, 30, 40, 60, 78), (30.0, 60.0, 90.0, 120.0, 180.0),
                seeds=8, budget_s=180.0, width=640, height=480, curve_scene_count=4)
QUICK = Protocol(("m8_1",), (20, 78), (60.0, 180.0), seeds=1, budget_s=180.0, width=640, height=480,
                 curve_scene_count=1)
"""One scene, two points per curve (the second is the whole scan: the "all" case), the full 180 s
field: 4 fields, ~20 min on 2 CPU cores (6 fields took 36 min beside another job).
Shorter fields found nothing to fit on this machine: 45 s at 320×240 (12 dB) and 60 s at
640×480 (27 dB, but found 0–2 of 11 objects)."""
SMOKE = Protocol(("default",), (8, 16), (60.0, 180.0), seeds=1, budget_s=4.0, width=160, height=120,
                 curve_scene_count=1)
"""A seconds-sized run of the same machinery, for the test suite (numbers meaningless)."""


# ---------------------------------------------------------------------------------------------
# running cases through the cell


def _base_config(config: Any, proto: Protocol) -> Any:
    from fitngp.options import with_overrides

    # the protocol's field budget is wall-clock time, as when its stored cases were measured: no
    # step budget (global or local), evaluations every eval_every_s, and the quality gates off
    # (a benchmark measures what a field of that budget gives, however poor); or, with
    # proto.max_steps, a step budget and evaluations every eval_every_steps (the config's)
    budget: dict[str, Any] = ({"max_steps": proto.max_steps, "local_steps": proto.local_steps or 60}
                              if proto.max_steps > 0 else
                              {"max_steps": 100000, "local_steps": 100000, "eval_every_steps": 0})
    return with_overrides(config, camera={"width": proto.width, "height": proto.height},
                          field={"budget_s": proto.budget_s, **budget, "gate_min_psnr_db": 0,
                                 "gate_min_step_fraction": 0, "gate_max_occupied": 1},
                          fit={"gate_min_objects": 0})


def scan_scene(config: Any, proto: Protocol, scene: str, work: Path, log=print) -> Path:
    """Scan ``scene`` once on the simulated cell (78 views); returns the scan run folder."""
    from fitngp.cell.cell import Cell
    from fitngp.cell.machine import Stage
    from fitngp.cell.runs import RunFolder

    root = work / f"scan_{Path(scene).stem}"   # a built-in scene's name, or a scene YAML's file name
    if root.is_dir() and RunFolder.open(root).is_done(Stage.SCAN):
        return root
    cfg = _base_config(config, proto)
    scan_with(Cell.from_config(cfg, sim=True, scene=scene, runs_dir=work), scene, root)
    log(f"  scanned {scene}")
    return root


def scan_with(cell: Any, scene: str, root: Path) -> None:
    """Connect ``cell`` (a simulated one), run its scan stage into a new run folder ``root``
    (replacing one there) and close it."""
    from fitngp.cell.machine import Stage, State
    from fitngp.cell.runs import RunFolder

    try:
        cell.connect()
        if root.is_dir():
            shutil.rmtree(root)
        run = RunFolder.create(root.parent, cell.config, name=root.name)
        run.mark(Stage.SCAN, "pending")
        state = _run_stages(cell, run, (Stage.SCAN,))
        if state is not State.DONE and not run.is_done(Stage.SCAN):
            raise RuntimeError(f"scan of {scene} ended in {state}")
    finally:
        cell.close()


def _run_stages(cell: Any, run: Any, stages: tuple) -> Any:
    """Run some of the job's stages in ``run`` through the cell's own stage functions and fault
    policy (the same code as a full job)."""
    from fitngp.cell.machine import Stage, State
    from fitngp.cell.pipeline import StageContext

    for stage in stages:
        ctx = StageContext(cell.config, run, cell.arm, cell.camera, cell.gripper, cell.channel, stage,
                           sim_world=cell.sim_world)
        run.mark(stage, "running")
        ok = cell.pipeline[stage](ctx)
        if not ok:
            run.mark(stage, "interrupted")
            return State.STOPPED
        run.mark(stage, "done")
    return State.DONE if stages[-1] is Stage.FIT else State.READY


def subset_dataset(src_scan: Path, dst_scan: Path, keep: list[int]) -> None:
    """Write a dataset holding only the frames with view indices in ``keep`` (images linked)."""
    doc = json.loads((src_scan / "transforms.json").read_text())
    frames = [f for f in doc["frames"] if int(f.get("fitngp", {}).get("view_index", -1)) in set(keep)]
    dst_scan.mkdir(parents=True, exist_ok=True)
    (dst_scan / "images").mkdir(exist_ok=True)
    for f in frames:
        src = src_scan / f["file_path"]
        dst = dst_scan / f["file_path"]
        if not dst.exists():
            try:
                dst.hardlink_to(src)
            except OSError:
                shutil.copy2(src, dst)
    for name in ("truth.json",):
        if (src_scan / name).is_file():
            shutil.copy2(src_scan / name, dst_scan / name)
    truth_dir = src_scan / "truth"
    if truth_dir.is_dir() and not (dst_scan / "truth").exists():
        try:
            (dst_scan / "truth").symlink_to(truth_dir.resolve(), target_is_directory=True)
        except OSError:
            shutil.copytree(truth_dir, dst_scan / "truth")
    from fitngp.io import atomic_write_json

    atomic_write_json(dst_scan / "transforms.json", {**doc, "frames": frames})


def view_indices(scan: Path) -> list[int]:
    doc = json.loads((scan / "transforms.json").read_text())
    return sorted(int(f["fitngp"]["view_index"]) for f in doc["frames"])


def camera_directions(scan: Path) -> dict[int, np.ndarray]:
    """Unit vector from the scan centre to each camera (for the coverage curve)."""
    doc = json.loads((scan / "transforms.json").read_text())
    pos = {int(f["fitngp"]["view_index"]): np.asarray(f["transform_matrix"], float)[:3, 3] for f in doc["frames"]}
    centre = np.mean(list(pos.values()), axis=0)
    centre[2] = 0.0
    return {k: (p - centre) / np.linalg.norm(p - centre) for k, p in pos.items()}


def random_views(views: list[int], n: int, seed: int) -> list[int]:
    """The views-curve subset: ``n`` of the scan's views drawn with ``default_rng(1000 · seed + n)``
    (so a seed draws the same views on every scene of the same scan poses)."""
    return sorted(np.random.default_rng(1000 * seed + n).choice(views, size=n, replace=False).tolist())


def coverage_reference(views: list[int], seed: int) -> int:
    """The coverage curve's reference view of ``seed``, drawn with ``default_rng(7000 + seed)``."""
    return int(np.random.default_rng(7000 + seed).choice(views))


def coverage_views(views: list[int], dirs: dict[int, np.ndarray], angle: float, seed: int) -> list[int]:
    """The coverage-curve subset: the views within ``angle`` degrees of the seed's reference view, as
    seen from the scan centre (``dirs``: :func:`camera_directions`)."""
    ref = dirs[coverage_reference(views, seed)]
    return [v for v in views if np.degrees(np.arccos(np.clip(dirs[v] @ ref, -1, 1))) <= angle + 1e-9]


def run_case(config: Any, proto: Protocol, scene: str, scan_root: Path, work: Path, name: str,
             keep: list[int] | None = None, field_overrides: dict | None = None,
             fit_overrides: dict | None = None, reuse_field_from: Path | None = None) -> dict:
    """One case: (a subset of) a scan → field → proposals → fit, scored against the truth."""
    from fitngp.cell.machine import Stage
    from fitngp.cell.runs import RunFolder
    from fitngp.options import with_overrides

    cfg = _base_config(config, proto)
    if field_overrides:
        cfg = with_overrides(cfg, field=field_overrides)
    if fit_overrides:
        cfg = with_overrides(cfg, fit=fit_overrides)
    root = work / name
    old = None
    if reuse_field_from is not None and Path(reuse_field_from).resolve() == root.resolve():
        old = root.with_name(name + ".refit")   # a refit on the case's own field: keep it aside
        # where a refit stopped part way, the field it kept aside is the case's field: keep using it
        if not (old / "field" / "field.pt").is_file():
            if old.exists():
                shutil.rmtree(old)
            root.rename(old)
        reuse_field_from = old
    if root.exists():
        shutil.rmtree(root)
    run = RunFolder.create(work, cfg, name=name)
    src = RunFolder.open(scan_root).scan_dir
    subset_dataset(src, run.scan_dir, keep if keep is not None else view_indices(src))
    run.mark(Stage.SCAN, "done")
    stages: tuple = (Stage.FIELD, Stage.PROPOSE, Stage.FIT)
    if reuse_field_from is not None:
        shutil.copytree(RunFolder.open(reuse_field_from).field_dir, run.field_dir, dirs_exist_ok=True)
        run.mark(Stage.FIELD, "done")
        stages = (Stage.PROPOSE, Stage.FIT)
    from fitngp.cell.cell import Cell

    cell = Cell.from_config(cfg, sim=True, scene=scene, runs_dir=work)
    t0 = time.time()
    try:
        _run_stages(cell, run, stages)
    finally:
        cell.close()
    if old is not None:
        shutil.rmtree(old)
    stamp = machine_stamp()
    return {"scene": scene, "case": name, "views": len(keep) if keep is not None else None,
            "seconds": round(time.time() - t0, 1), **{k: stamp[k] for k in ("commit", "cpu", "cores")},
            **score_run(run.root)}


def score_run(root: Path) -> dict:
    """Absolute and pairwise errors of a finished run against its truth (symmetry-aware)."""
    from fitngp.fitting.metrics import match_to_truth, relative_errors
    from fitngp.fitting.results import load_truth

    root = Path(root)
    truth, _ = load_truth(root / "scan" / "truth.json")
    poses = json.loads((root / "poses.json").read_text())["objects"]
    est = [(o["model"], np.asarray(o["base_T_obj"], float)) for o in poses]
    pairs = match_to_truth(est, [(t.model, t.base_T_obj) for t in truth])
    abs_t, abs_r, Te, Tt, syms = [], [], [], [], []
    for ti, ei in pairs:
        if ei is None:
            continue
        t = truth[ti]
        T = est[ei][1]
        abs_t.append(float(np.linalg.norm(T[:3, 3] - t.base_T_obj[:3, 3]) * 1000))
        abs_r.append(float(t.symmetry.rotation_error_deg(T[:3, :3], t.base_T_obj[:3, :3])))
        Te.append(T)
        Tt.append(t.base_T_obj)
        syms.append(t.symmetry)
    pm, pd = relative_errors(Te, Tt, syms)
    field_report = {}
    fr = root / "field" / "report.json"
    if fr.is_file():
        try:
            field_report = json.loads(fr.read_text())
        except json.JSONDecodeError:
            field_report = {}
    fit_report = json.loads((root / "fit_report.json").read_text()) if (root / "fit_report.json").is_file() else {}
    return {"objects": len(truth), "found": len(abs_t), "results": len(poses),
            "abs_translation_mm": abs_t, "abs_rotation_deg": abs_r,
            "pair_translation_mm": pm.tolist(), "pair_rotation_deg": pd.tolist(),
            "psnr": field_report.get("held_out_psnr"), "field_s": field_report.get("elapsed_s"),
            # the budget is wall-clock time, so how far the field got in it is the machine's speed
            "field_steps": field_report.get("steps"), "field_rays_per_s": field_report.get("rays_per_s"),
            "fit_s": fit_report.get("seconds") or fit_report.get("elapsed_s")}


# ---------------------------------------------------------------------------------------------
# aggregation


def _seconds(v: Any) -> Any:
    """The fit's time: a number, or its per-phase dict's total."""
    if isinstance(v, dict):
        v = v.get("total")
    return round(float(v), 1) if isinstance(v, (int, float)) else "-"


def _median(xs: list[float]) -> float:
    return float(np.median(xs)) if xs else float("nan")


def pooled(cases: list[dict]) -> dict[str, float]:
    """Medians pooled over cases (the paper pools all object pairs of all scenes)."""
    pt = [x for c in cases for x in c["pair_translation_mm"]]
    pr = [x for c in cases for x in c["pair_rotation_deg"]]
    at = [x for c in cases for x in c["abs_translation_mm"]]
    ar = [x for c in cases for x in c["abs_rotation_deg"]]
    n_obj = sum(c["objects"] for c in cases)
    ok2 = sum(1 for t, r in zip(at, ar) if t <= 2 and r <= 2)
    ok5 = sum(1 for t, r in zip(at, ar) if t <= 5 and r <= 5)
    return {"pair_mm": _median(pt), "pair_deg": _median(pr), "abs_mm": _median(at), "abs_deg": _median(ar),
            "found": sum(c["found"] for c in cases), "objects": n_obj,
            "success_2": ok2 / n_obj if n_obj else float("nan"), "success_5": ok5 / n_obj if n_obj else float("nan")}


@dataclass
class PlannedCase:
    """One case of the protocol: its key, the call that computes it, and the case whose field it
    reuses (which must be finished first)."""

    key: str
    fn: Callable[..., dict]
    after: str | None = None


def plan_paper(config: Any, out: Path, proto: Protocol, log=print) -> tuple[list[PlannedCase], dict]:
    """Every case of the protocol in the order it runs, and how the tables are made of them.

    The curves run seed by seed over every scene and point (seed 0 of everything, then seed 1, …),
    so that a long run stopped part way has whole seeds to report. A curve point that keeps every
    view (78 views, coverage ≥ 90° on the M8 scans) is the scene's "all" case, once.
    """
    work = Path(out) / "work"
    work.mkdir(parents=True, exist_ok=True)
    plan: list[PlannedCase] = []
    layout: dict = {"all": [], "no_refine": [], "no_normals": [], "views": {}, "coverage": {}}
    for scene in proto.scenes:
        log(f"scene {scene}")
        scan_root = scan_scene(config, proto, scene, work, log)
        case = partial(run_case, config, proto, scene, scan_root, work)
        plan.append(PlannedCase(f"{scene}-all", partial(case, f"{scene}-all")))
        # the same field as "all" (copied into its own case, where a refit finds it), fitted
        # without the normal samples
        own = (work / f"{scene}-no_normals" / "field" / "field.pt").is_file()
        shared = {} if own else {"reuse_field_from": work / f"{scene}-all"}
        plan.append(PlannedCase(f"{scene}-no_normals",
                                partial(case, f"{scene}-no_normals", fit_overrides={"use_normal_samples": False},
                                        **shared), after=None if own else f"{scene}-all"))
        plan.append(PlannedCase(f"{scene}-no_refine",
                                partial(case, f"{scene}-no_refine", field_overrides={"refine_poses": False})))
        for k in ("all", "no_normals", "no_refine"):
            layout[k].append(f"{scene}-{k}")
    curve_scenes = proto.scenes[: proto.curve_scene_count]
    views: dict[str, list[int]] = {}
    dirs: dict[str, dict[int, np.ndarray]] = {}
    for scene in curve_scenes:
        src = work / f"scan_{scene}" / "scan"
        views[scene] = view_indices(src)
        dirs[scene] = camera_directions(src)
    for seed in range(proto.seeds):
        for scene in curve_scenes:
            case = partial(run_case, config, proto, scene, work / f"scan_{scene}", work)
            all_views = views[scene]
            for n in proto.views_curve:
                pts = layout["views"].setdefault(n, [])
                if n >= len(all_views):
                    if seed == 0:
                        pts.append(f"{scene}-all")
                    continue
                keep = random_views(all_views, n, seed)
                key = f"{scene}-views{n}-s{seed}"
                plan.append(PlannedCase(key, partial(case, key, keep)))
                pts.append(key)
            for ang in proto.coverage_curve:
                pts = layout["coverage"].setdefault(ang, [])
                keep = coverage_views(all_views, dirs[scene], ang, seed)
                if len(keep) == len(all_views):
                    if f"{scene}-all" not in pts:
                        pts.append(f"{scene}-all")
                    continue
                key = f"{scene}-cov{int(ang)}-s{seed}"
                plan.append(PlannedCase(key, partial(case, key, keep)))
                pts.append(key)
    return plan, layout


def run_paper(config: Any, out: Path, proto: Protocol, log=print, refit: bool = False, jobs: int = 1,
              report_only: bool = False, ray: str | None = None) -> Path:
    """Run (or continue) the protocol; write ``OUT/paper.md``, ``paper.json`` and the plots.

    ``refit``: every case whose field is in ``OUT/work/`` is proposed and fitted again on that
    field (after a change to the proposals or the fit; the fields are not retrained), the others
    are run. Each case is stamped with the commit it was fitted at, so a refit that stops
    continues where it stopped.

    ``jobs``: cases run in that many worker processes at once, each with its share of the cores
    (``cores // jobs`` torch threads). A case that reuses another's field waits for it.

    ``report_only``: run nothing; write the report from the cases stored so far (a long run that is
    still going, or one stopped part way). The protocol line says how many cases are missing.

    ``ray``: run the cases as tasks on this Ray cluster instead (``local``, ``auto`` or
    ``HOST:PORT``; :mod:`fitngp.bench.cluster`), each asking for ``field.threads`` CPUs (1 where
    that is 0); ``jobs`` is then unused.
    """
    out = Path(out)
    store = CaseStore(out)
    commit = machine_stamp()["commit"]
    plan, layout = plan_paper(config, out, proto, log)
    work = out / "work"

    def todo(c: PlannedCase, stored: dict | None) -> Callable[[], dict] | None:
        """What to compute for ``c`` (None: its stored result stands)."""
        if report_only:
            return None
        if refit and stored is not None and stored.get("refit_commit") == commit:
            return None
        if refit and any((work / k / "field" / "field.pt").is_file() for k in (c.key, c.key + ".refit")):
            return partial(_stamped, partial(c.fn, reuse_field_from=work / c.key), commit)
        if stored is not None:
            return None
        return partial(_stamped, c.fn, commit) if refit else c.fn

    done: dict[str, dict] = {}
    pending = []
    for c in plan:
        stored = store.get(c.key)
        fn = todo(c, stored)
        if fn is not None:
            pending.append((c, fn))
        elif stored is not None:
            log(f"  {c.key}: already done (resumed)")
            done[c.key] = stored
    if pending:
        log(f"{len(pending)} case(s) to run of {len(plan)}, " + (f"as tasks on Ray ({ray})" if ray else
                                                                 f"{jobs} at a time"))
    if ray is not None and pending:
        from fitngp.bench.cluster import run_on_ray

        done.update(run_on_ray(pending, store, ray, case_cpus(config), log))
    elif jobs <= 1:
        for c, fn in pending:
            done[c.key] = store.put(c.key, _timed(fn))
    else:
        done.update(_run_parallel(pending, store, jobs, log))
    missing = [c.key for c in plan if c.key not in done]
    results = {k: [done[key] for key in layout[k] if key in done] for k in ("all", "no_refine", "no_normals")}
    curves = {k: {x: [done[key] for key in keys if key in done] for x, keys in layout[k].items()}
              for k in ("views", "coverage")}
    curves = {k: {x: cs for x, cs in v.items() if cs} for k, v in curves.items()}
    return write_paper_report(out, proto, results, curves, planned=len(plan), missing=missing)


def case_cpus(config: Any) -> int:
    """The CPUs a case asks a cluster for: ``field.threads`` (1 where it is 0, all cores: a
    cluster's node is shared by the cases it runs)."""
    return max(1, int(config.field.threads))


def _stamped(fn: Callable[..., dict], commit: str) -> dict:
    return {**fn(), "refit_commit": commit}


def _worker_init(threads: int) -> None:
    import os

    os.environ["OMP_NUM_THREADS"] = str(threads)  # before torch starts its thread pool
    import torch

    torch.set_num_threads(threads)


def _timed(fn: Callable[[], dict]) -> dict:
    t0 = time.time()
    return {**fn(), "wall_s": round(time.time() - t0, 2)}


def _run_parallel(pending: list, store: CaseStore, jobs: int, log) -> dict[str, dict]:
    """Run the cases in ``jobs`` spawned worker processes; each result is stored as it finishes.

    Stopping the benchmark (Ctrl-C, or SIGTERM) stops the workers too; the cases they were running
    are run again by the next invocation (a refit that stopped part way finds its field again).
    """
    import multiprocessing
    import os
    import signal

    threads = max(1, (os.cpu_count() or 1) // jobs)
    waiting = list(pending)
    keys = {c.key for c, _ in pending}
    finished: dict[str, dict] = {}
    running: dict = {}
    ctx = multiprocessing.get_context("spawn")  # never fork a process that holds torch threads
    pool = ctx.Pool(processes=jobs, initializer=_worker_init, initargs=(threads,), maxtasksperchild=1)

    def stop(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, stop)
    try:
        while waiting or running:
            for item in list(waiting):
                c, fn = item
                if len(running) >= jobs:
                    break
                if c.after is not None and c.after in keys and c.after not in finished:
                    continue   # its field is not trained yet
                waiting.remove(item)
                log(f"  {c.key}: started")
                running[c.key] = (c, pool.apply_async(_timed, (fn,)))
            if not running:
                raise RuntimeError(f"cases wait on cases that cannot run: {[c.key for c, _ in waiting]}")
            for key, (_c, res) in list(running.items()):
                if not res.ready():
                    continue
                del running[key]
                result = store.put(key, res.get())
                finished[key] = result
                log(f"  {key}: done in {result['wall_s']:.0f} s ({len(finished)}/{len(pending)})")
            time.sleep(0.5)
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()
        signal.signal(signal.SIGTERM, old)
    return finished


def write_paper_report(out: Path, proto: Protocol, results: dict, curves: dict, planned: int | None = None,
                       missing: list[str] | None = None) -> Path:
    stamp = machine_stamp(_device())
    summary = {k: pooled(v) for k, v in results.items()}
    rows = []
    labels = {"all": "all", "no_refine": "without camera pose refinement", "no_normals": "without normal samples"}
    for k in ("all", "no_refine", "no_normals"):
        s = summary[k]
        pt, pr = PAPER[k]
        rows.append([labels[k], s["pair_mm"], s["pair_deg"], pt, pr, s["abs_mm"], s["abs_deg"],
                     f"{s['found']}/{s['objects']}", f"{100 * s['success_2']:.0f}%", f"{100 * s['success_5']:.0f}%"])
    main = markdown_table(["", "ours mm", "ours °", "paper mm", "paper °", "abs mm", "abs °", "found",
                           "≤2mm/2°", "≤5mm/5°"], rows)
    per_scene = markdown_table(
        ["scene", "objects", "found", "pair mm", "pair °", "abs mm", "abs °", "PSNR dB", "field s", "fit s"],
        [[c["scene"], c["objects"], c["found"], _median(c["pair_translation_mm"]), _median(c["pair_rotation_deg"]),
          _median(c["abs_translation_mm"]), _median(c["abs_rotation_deg"]),
          c["psnr"] if c["psnr"] is not None else "-", c["field_s"] or "-", _seconds(c["fit_s"])]
         for c in results["all"]])
    sections = [("Main result and ablations (median relative error over all object pairs)", main),
                ("Per scene (all)", per_scene)]
    plots = {}
    for curve, xlabel in (("views", "views (random subset of the scan)"),
                          ("coverage", "coverage: views within this angle of a reference view (deg)")):
        pts = sorted(curves.get(curve, {}).items())
        if not pts:
            continue
        xs = [float(x) for x, _ in pts]
        ys_t = [pooled(cs)["pair_mm"] for _, cs in pts]
        ys_r = [pooled(cs)["pair_deg"] for _, cs in pts]
        path_t = line_plot(out / f"paper_{curve}.png", xs, {"translation (mm)": ys_t, "rotation (deg)": ys_r},
                           xlabel, "median pair error",
                           f"{curve} curve ({proto.seeds} seed(s) per point"
                           + (f"; {planned - len(missing)} of {planned} cases done)" if missing and planned else ")"),
                           reference={"5 mm / 5°": 5.0})
        plots[curve] = path_t.name
        table = markdown_table([xlabel, "pair mm", "pair °", "found", "runs", "per-run mm", "per-run °"],
                               [[x, t, r, f"{pooled(cs)['found']}/{pooled(cs)['objects']}", len(cs),
                                 _spread(cs, "pair_translation_mm"), _spread(cs, "pair_rotation_deg")]
                                for (x, cs), t, r in zip(pts, ys_t, ys_r)])
        sections.append((f"{curve.capitalize()} curve", f"![{curve}]({path_t.name})\n\n{table}"))
    by_machine = _by_machine(curves)
    if by_machine:
        sections.append(("Curve points by machine", by_machine))
    by_seed = _by_seed(curves)
    if by_seed:
        sections.append(("Curve points by seed", by_seed))
    n_curve = min(proto.curve_scene_count, len(proto.scenes))
    curves_txt = (f"{proto.seeds} seed(s) per curve point; curves on {n_curve} scene(s)"
                  if proto.views_curve or proto.coverage_curve else "curves not run (--no-curves)")
    budget = (f"field budget {proto.max_steps} steps (+{proto.local_steps or 60} per local field, cap "
              f"{proto.budget_s:g} s)" if proto.max_steps > 0 else f"field budget {proto.budget_s:g} s")
    proto_txt = f"scenes {', '.join(proto.scenes)}; {proto.width}×{proto.height}; {budget}; {curves_txt}"
    every = {c["key"]: c for cs in results.values() for c in cs}
    every.update({c["key"]: c for v in curves.values() for cs in v.values() for c in cs})
    commits = sorted({c.get("refit_commit") or c.get("commit") or "unknown" for c in every.values()})
    if planned is not None:
        proto_txt += f"\n\n{len(every)} of {planned} cases done"
        if missing:
            proto_txt += (f"; {len(missing)} not run yet (the figures below are over the cases done; rerun the "
                          f"same command to continue)")
        proto_txt += f"; fitted at commit(s) {', '.join(commits)}."
    proto_txt += _speed_line(list(every.values()))
    sections.insert(0, ("Protocol", proto_txt))
    raw = {"protocol": proto.__dict__, "summary": summary, "cases": results, "missing": missing or [],
           "curves": {k: {str(x): cs for x, cs in v.items()} for k, v in curves.items()}, "plots": plots}
    return write_report(out, "paper", "fitngp bench paper — the paper's protocol on the simulated cell",
                        stamp, sections, raw)


def _speed_line(cases: list[dict]) -> str:
    """Where the cases ran and how many steps their fields got in the wall-clock budget: a slower
    (or busier) machine gives fewer steps and worse fields, so such cases do not compare."""
    cpus = Counter(c["cpu"] for c in cases if c.get("cpu"))
    txt = ""
    if cpus:
        txt += "\n\nCases run on: " + ", ".join(f"{k} ({n})" for k, n in sorted(cpus.items()))
        if len(cases) > cpus.total():
            txt += f", {len(cases) - cpus.total()} not recorded"
        txt += "."
    steps = _field_steps(cases)
    if not steps:
        return txt
    med = float(np.median(steps))
    txt += (f"\n\nField steps in the budget: median {med:.0f}, {min(steps):.0f}–{max(steps):.0f} over the "
            f"{len(steps)} case(s) that recorded them")
    slow = sum(s < 0.6 * med for s in steps)
    if slow:
        txt += f"; {slow} got under 60% of the median (a slower or busier machine: compare with care)"
    return txt + "."


def _by_machine(curves: dict) -> str | None:
    """The curve points whose runs came from more than one machine, split by machine.

    The field's budget is wall-clock time, so the machine is part of a case; where one curve point
    mixes runs of two CPUs (a protocol continued elsewhere), this shows whether they agree. Cases
    stored before the CPU was recorded are "not recorded". None when every case ran on one machine.
    """
    def machine(c: dict) -> str:
        return c.get("cpu") or "not recorded"

    rows = []
    for curve, unit in (("views", " views"), ("coverage", "°")):
        for x, cs in sorted(curves.get(curve, {}).items()):
            groups: dict[str, list[dict]] = {}
            for c in cs:
                groups.setdefault(machine(c), []).append(c)
            if len(groups) < 2:
                continue
            for name, g in sorted(groups.items()):
                s = pooled(g)
                steps = _field_steps(g)
                rows.append([f"{float(x):g}{unit}", name, len(g), f"{s['found']}/{s['objects']}", s["pair_mm"],
                             s["pair_deg"], _spread(g, "pair_translation_mm"),
                             f"{np.median(steps):.0f}" if steps else "-"])
    if not rows:
        return None
    return ("Where a point's runs came from different machines (different seeds, so the split also "
            "compares seeds):\n\n"
            + markdown_table(["point", "machine", "runs", "found", "pair mm", "pair °", "per-run mm",
                              "field steps"], rows))


def _seed(c: dict) -> int | None:
    """The seed of a curve case, from its key (`m8_1-views10-s4`); None for a scene's "all" case."""
    tail = str(c.get("key") or c.get("case") or "").rsplit("-", 1)[-1]
    return int(tail[1:]) if tail[:1] == "s" and tail[1:].isdigit() else None


def _by_seed(curves: dict) -> str | None:
    """Each seed's runs at each curve point, pooled over the scenes: objects found and pair median.

    A seed draws the same view subsets (and coverage reference view) on every scene, so a hard
    subset shows as one row that is worse at several points. A scene's "all" case, which some points
    borrow, belongs to no seed and is left out. None when no curve case is stored.
    """
    cols = [(curve, x, f"{float(x):g}{unit}") for curve, unit in (("views", " views"), ("coverage", "°"))
            for x in sorted(curves.get(curve, {}))
            if any(_seed(c) is not None for c in curves[curve][x])]
    seeds = sorted({sd for sd in (_seed(c) for curve, x, _ in cols for c in curves[curve][x]) if sd is not None})
    if not seeds:
        return None
    rows = []
    for seed in seeds:
        row: list[Any] = [seed]
        for curve, x, _ in cols:
            g = [c for c in curves[curve][x] if _seed(c) == seed]
            s = pooled(g) if g else None
            mm = f"{s['pair_mm']:.2f}" if s and np.isfinite(s["pair_mm"]) else "-"
            row.append(f"{s['found']}/{s['objects']} · {mm}" if s else "-")
        rows.append(row)
    return ("Objects found and median pair error (mm) of each seed's runs, pooled over the scenes "
            "(a seed draws the same views on every scene):\n\n"
            + markdown_table(["seed"] + [name for _, _, name in cols], rows))


def _field_steps(cases: list[dict]) -> list[float]:
    """The field steps of the cases that recorded them (those stored before did not)."""
    return [c["field_steps"] for c in cases if isinstance(c.get("field_steps"), (int, float))]


def _spread(cases: list[dict], key: str) -> str:
    """The range of the runs' own medians at a curve point (how much one seed or scene moves it)."""
    meds = [_median(c[key]) for c in cases if c[key]]
    return f"{min(meds):.2f}–{max(meds):.2f}" if meds else "-"


def _device() -> str:
    try:
        import torch

        return f"cuda ({torch.cuda.get_device_name(0)})" if torch.cuda.is_available() else "cpu"
    except Exception:  # torch missing is reported elsewhere
        return "cpu"
