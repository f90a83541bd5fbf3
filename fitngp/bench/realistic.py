"""``fitngp bench realistic [--quick]``: the whole job on the realistic suite.

The suite (``config/realistic/``, :mod:`fitngp.sim.suite`): 6 scenes of 7-12 parts from five
families (fasteners, washers, brackets, thin parts, turned parts; 5 mm to 15 cm; steel, bright
aluminium, dark plastic) with 2-4 distractors each (in no catalogue), on a printed mat on a
bench with the robot's base and a wall in view, rendered by the physically based path
(:mod:`fitngp.sim.pbr`) with a real arm's pose error and lens distortion
(``config/realistic/cell.yaml``). The catalogue has every mesh in its CAD frame.

First the integrator's step, as on a customer's cell (``Suite.calibrate``): the cell's
calibration (``fitngp calibrate --headless --sim``: the ChArUco board on the mat, rendered by the
same physically based path, Tsai hand-eye), cached under the work folder; its hand-eye is the
cell's for every scene (so the part of the arm's error common to all views that a calibration
absorbs is gone, as on a real cell). Then per scene, the cell's own stages, as ``fitngp run
--headless --sim`` runs them: the scan (the cell's real scan plan on the simulated arm; the
renders are cached under the work folder, keyed by the scene and every setting that changes an
image), then field, proposals and fit on it.
Scored against the truth in each model's canonical frame (``ObjectModel.file_T_model``), so
symmetric parts are scored about their own axes:

- found: a true object with an estimate of its model within 20 mm; wrong model: an estimate of
  another model at a true object; phantoms: estimates at a distractor or at nothing;
- within 2 mm / 2° and 5 mm / 5° (absolute, base frame), median absolute and pair errors;
- the field's steps, held-out PSNR and occupied fraction; seconds per stage.

Summaries go to ``OUT`` (``--out``, by default ``runs/bench/realistic/``: ``realistic.md``,
``realistic.json``, one plot); renders, runs and per-scene cases to the work folder
(``runs/bench_realistic/``), which a rerun resumes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fitngp.bench.store import CaseStore, machine_stamp, markdown_table, write_report

REALISTIC_CONFIG = Path(__file__).resolve().parents[2] / "config" / "realistic" / "cell.yaml"


@dataclass(frozen=True)
class Suite:
    """What a realistic run does."""

    scenes: tuple[str, ...]
    views: int          # of the cell's scan plan (0 = all 78)
    spp: int
    width: int
    height: int
    steps: int          # the global field's step budget (field.max_steps)
    local_steps: int    # each local field's (field.local_steps)
    cap_s: float        # the field's wall-clock cap (field.budget_s)
    calibrate: bool = True   # run the integrator's calibration first and scan with its hand-eye


ALL_SCENES = ("r1_fasteners", "r2_brackets_touching", "r3_plate_and_thin", "r4_dark_plastic", "r5_dense_touching",
              "r6_all_families")
FULL = Suite(ALL_SCENES, views=40, spp=4, width=640, height=480, steps=800, local_steps=60, cap_s=600.0)
"""40 of the plan's 78 views at 4 spp (denoised) and the cell's default field budget (800 global steps,
60 per local field, the 600 s cap): the views are reduced from the cell's 78 to fit the hour on a
2-core machine."""
QUICK = Suite(ALL_SCENES[:2], views=24, spp=6, width=640, height=480, steps=800, local_steps=60, cap_s=600.0)
"""Two scenes, 24 views at 6 spp, the default field budget: ~15 min."""
SMOKE = Suite(ALL_SCENES[1:2], views=6, spp=2, width=96, height=72, steps=6, local_steps=4, cap_s=60.0,
              calibrate=False)
"""Seconds-sized, for the tests (numbers meaningless)."""


def suite_config(config: Any, suite: Suite) -> Any:
    """The suite's cell: a step budget (the same field on any machine), and the quality gates off —
    a benchmark measures what the job finds; the gates that would stop an operator's job are
    reported beside (``gates`` in each case)."""
    from fitngp.config import with_overrides

    return with_overrides(config, camera={"width": suite.width, "height": suite.height},
                          field={"max_steps": suite.steps, "local_steps": suite.local_steps, "budget_s": suite.cap_s,
                                 "gate_min_psnr_db": 0, "gate_min_step_fraction": 0, "gate_max_occupied": 1},
                          fit={"gate_min_objects": 0},
                          scan={"views": suite.views, "min_views": min(suite.views or 78, 20)},
                          sim={"render": {"pbr_spp": suite.spp}})


def calibrate_suite(config: Any, work: Path, log=print) -> Path:
    """The integrator's calibration on the suite's simulated cell (board, 20 poses, Tsai hand-eye),
    cached under ``work/calibration/KEY`` (KEY: every setting that changes its images or its arm);
    returns its ``hand_eye.yaml``. Raises the calibration's own error where the board is not usable."""
    from fitngp.cell.calibrate import calibrate_configured
    from fitngp.config import with_overrides

    h = hashlib.sha256()
    _hash_sections(h, config, ("camera", "sim", "arm", "calibration", "board", "cell"))
    out = Path(work) / "calibration" / h.hexdigest()[:10]
    hand_eye = out / "hand_eye.yaml"
    if hand_eye.is_file():
        return hand_eye
    # its record of "the current calibration" stays in the work folder: the folder the suite runs
    # in keeps its own cell's
    cfg = with_overrides(config, arm={"driver": "sim"}, camera={"driver": "sim"},
                         calibration={"current": str((out / "current.yaml").resolve())})
    t0 = time.time()
    calibrate_configured(cfg, out)
    log(f"  calibrated the cell in {time.time() - t0:.0f} s ({hand_eye})")
    return hand_eye


def scene_path(name: str) -> Path:
    from fitngp.sim.suite import SUITE_DIR

    return SUITE_DIR / "scenes" / f"{name}.yaml"


def render_key(config: Any, scene: str) -> str:
    """A key of everything that changes the scene's images and truth: the scene file and its meshes,
    the camera, the scan, the simulated errors and the renderer."""
    path = scene_path(scene)
    h = hashlib.sha256(path.read_bytes())
    for m in sorted(path.parent.parent.glob("*/*.ply")):
        h.update(m.name.encode())
        h.update(str(m.stat().st_size).encode())
    _hash_sections(h, config, ("camera", "scan", "sim", "arm"))
    return h.hexdigest()[:10]


# keys that never change an image, a pose or the truth: where renders are cached (sim.render_cache)
_NOT_HASHED = {"sim": ("render_cache",)}


def _hash_sections(h: Any, config: Any, sections: tuple[str, ...]) -> None:
    """Feed these config sections (every key, sorted, but those of ``_NOT_HASHED``) to the hash ``h``."""
    for section in sections:
        d = dataclasses.asdict(getattr(config, section))
        for k in _NOT_HASHED.get(section, ()):
            d.pop(k, None)
        h.update(json.dumps(d, sort_keys=True, default=str).encode())


def scan_scene(config: Any, scene: str, work: Path, log=print) -> tuple[Path, float]:
    """The scene scanned by the simulated cell (the cell's scan stage); cached: (scan run, seconds)."""
    from fitngp.bench.paper import scan_with
    from fitngp.cell.cell import Cell
    from fitngp.cell.machine import Stage
    from fitngp.cell.runs import RunFolder

    root = work / "scans" / f"{scene}-{render_key(config, scene)}"
    stamp = root / "scan_seconds.json"
    if root.is_dir() and RunFolder.open(root).is_done(Stage.SCAN) and stamp.is_file():
        return root, float(json.loads(stamp.read_text())["seconds"])
    cell = Cell.from_config(config, sim=True, scene=str(scene_path(scene)), runs_dir=root.parent)
    t0 = time.time()
    scan_with(cell, scene, root)
    secs = time.time() - t0
    stamp.write_text(json.dumps({"seconds": round(secs, 1)}))
    log(f"  scanned {scene} in {secs:.0f} s")
    return root, secs


def run_scene(config: Any, scene: str, scan_root: Path, work: Path, log=print) -> dict:
    """Field → proposals → fit on the scene's scan through the cell's stages; scored."""
    from fitngp.bench.paper import _run_stages, subset_dataset, view_indices
    from fitngp.cell.cell import Cell
    from fitngp.cell.machine import Stage
    from fitngp.cell.runs import RunFolder

    root = work / "runs" / scene
    if root.exists():
        shutil.rmtree(root)
    run = RunFolder.create(root.parent, config, name=scene)
    src = RunFolder.open(scan_root).scan_dir
    subset_dataset(src, run.scan_dir, view_indices(src))
    run.mark(Stage.SCAN, "done")
    cell = Cell.from_config(config, sim=True, scene=str(scene_path(scene)), runs_dir=root.parent)
    seconds: dict[str, float] = {}
    try:
        for stage in (Stage.FIELD, Stage.PROPOSE, Stage.FIT):
            t0 = time.time()
            _run_stages(cell, run, (stage,))
            seconds[stage.value] = round(time.time() - t0, 1)
            log(f"    {scene}: {stage.value} {seconds[stage.value]:.0f} s")
    finally:
        cell.close()
    from fitngp.fitting.catalogue import load_catalogue

    catalogue = load_catalogue(config.resolve(config.objects.catalogue), n_points=256)
    return {"scene": scene, "seconds": seconds, **score_realistic(run.root, catalogue)}


def score_realistic(root: Path, catalogue: Any) -> dict:
    """A finished run against its truth, in each model's canonical frame."""
    from fitngp.fitting.metrics import match_to_truth, relative_errors
    from fitngp.sim.suite import family_of

    root = Path(root)
    truth = json.loads((root / "scan" / "truth.json").read_text())
    models = {e.model.name: e.model for e in catalogue.entries}
    tru = []
    for o in truth["objects"]:
        m = models.get(o["model"])
        T_file = np.asarray(o["base_T_obj"], float)
        tru.append((o["model"], m.from_file_frame(T_file) if m is not None else T_file))
    poses_p = root / "poses.json"
    poses = json.loads(poses_p.read_text())["objects"] if poses_p.is_file() else []
    est = [(o["model"], np.asarray(o["base_T_obj"], float)) for o in poses]
    pairs = match_to_truth(est, tru)
    per_object = []
    matched = set()
    Te, Tt, syms = [], [], []
    for ti, ei in pairs:
        name, model = truth["objects"][ti]["name"], tru[ti][0]
        row: dict[str, Any] = {"truth": name, "model": model, "family": family_of(model), "found": ei is not None}
        if ei is not None:
            matched.add(ei)
            T, Tg = est[ei][1], tru[ti][1]
            sym = models[model].symmetry
            row["translation_mm"] = float(np.linalg.norm(T[:3, 3] - Tg[:3, 3]) * 1000)
            row["rotation_deg"] = float(sym.rotation_error_deg(T[:3, :3], Tg[:3, :3]))
            Te.append(T)
            Tt.append(Tg)
            syms.append(sym)
        per_object.append(row)
    pm, pd = relative_errors(Te, Tt, syms) if len(Te) > 1 else (np.zeros(0), np.zeros(0))
    # the estimates that match nothing: another model at a true object, or a phantom (at a
    # distractor, or at nothing)
    distractors = truth.get("distractors", [])
    wrong, phantom_distractor, phantom_empty = 0, 0, 0
    for k, (_model, T) in enumerate(est):
        if k in matched:
            continue
        near_truth = min((np.linalg.norm(T[:3, 3] - Tg[:3, 3]) for _m, Tg in tru), default=np.inf)
        if near_truth < 0.02:
            wrong += 1
        elif distractors and _near_distractor(T[:3, 3], root, truth):
            phantom_distractor += 1
        else:
            phantom_empty += 1
    field = _json(root / "field" / "report.json")
    fit = _json(root / "fit_report.json")
    errs = truth.get("sim", {}).get("truth", {}).get("frame_errors", [])
    return {"objects": len(tru), "found": sum(r["found"] for r in per_object), "results": len(est),
            "wrong_model": wrong, "phantoms": phantom_distractor + phantom_empty,
            "phantoms_on_distractors": phantom_distractor, "phantoms_empty": phantom_empty,
            "per_object": per_object, "pair_translation_mm": pm.tolist(), "pair_rotation_deg": pd.tolist(),
            "psnr": field.get("held_out_psnr"), "field_steps": field.get("steps"),
            "occupied_fraction": field.get("occupied_fraction"), "samples_per_ray": field.get("samples_per_ray"),
            "rays_per_s": field.get("rays_per_s"), "proposals": fit.get("proposals"),
            "camera_error_rms_mm": _rms([e["translation_mm"] for e in errs]),
            "camera_error_rms_deg": _rms([e["rotation_deg"] for e in errs])}


def _near_distractor(p: np.ndarray, root: Path, truth: dict) -> bool:
    """Whether ``p`` lies within 10 mm of a distractor's surface (its mesh from the scene file)."""
    from fitngp.sim.scene import load_scene

    scene = load_scene(scene_path(truth["scene"]))
    for d in scene.distractors:
        v = d.world_mesh().vertices
        if np.all(p >= v.min(axis=0) - 0.01) and np.all(p <= v.max(axis=0) + 0.01):
            return True
    return False


def _json(p: Path) -> dict:
    try:
        return json.loads(p.read_text()) if p.is_file() else {}
    except json.JSONDecodeError:
        return {}


def _rms(xs: list[float]) -> float | None:
    return float(np.sqrt(np.mean(np.square(xs)))) if xs else None


def _median(xs: list[float]) -> float:
    return float(np.median(xs)) if len(xs) else float("nan")


def run_realistic(config: Any, out: Path, suite: Suite, work: Path | None = None, log=print, jobs: int = 1,
                  ray: str | None = None) -> Path:
    """Render (cached) and run every scene of ``suite``; write ``OUT/realistic[_quick].md`` + json + plot.

    Each scene is one case (its scan, then field, proposals and fit), stored as it finishes and
    skipped by a rerun at the same commit. ``jobs``: that many cases at once in worker processes
    (``cores // jobs`` torch threads each); ``ray``: as tasks on that Ray cluster
    (:mod:`fitngp.bench.cluster`), each asking for ``field.threads`` CPUs (1 where that is 0)."""
    from functools import partial

    from fitngp.bench.paper import PlannedCase, _run_parallel, _timed, case_cpus

    out = Path(out)
    tag = "" if suite == FULL else "_quick" if suite == QUICK else "_smoke"
    work = Path(work) if work is not None else Path(config.cell.runs_dir) / f"bench_realistic{tag}"
    work.mkdir(parents=True, exist_ok=True)
    cfg = suite_config(config, suite)
    # the suite's own hand-eye, never the "current" calibration of whatever folder it runs in (a
    # default cell's, calibrated for another hand-eye error, would move every camera of the scan)
    from fitngp.config import with_overrides

    cfg = with_overrides(cfg, camera={"hand_eye_file": str(calibrate_suite(cfg, work, log).resolve())
                                      if suite.calibrate else ""})
    store = CaseStore(work)
    commit = machine_stamp()["commit"]
    t_all = time.time()
    keys = {scene: f"{scene}-{render_key(cfg, scene)}-{commit}" for scene in suite.scenes}
    done: dict[str, dict] = {}
    pending = []
    for scene, key in keys.items():
        case = store.get(key)
        if case is None:
            c = PlannedCase(key, partial(realistic_case, cfg, scene, work))
            pending.append((c, c.fn))
        else:
            log(f"  {scene}: already done at {commit} (resumed)")
            done[key] = case
    if ray is not None and pending:
        from fitngp.bench.cluster import run_on_ray

        done.update(run_on_ray(pending, store, ray, case_cpus(cfg), log))
    elif jobs > 1 and len(pending) > 1:
        done.update(_run_parallel(pending, store, jobs, log))
    else:
        for c, fn in pending:
            done[c.key] = store.put(c.key, _timed(fn))
    cases = [done[keys[scene]] for scene in suite.scenes]
    wall = time.time() - t_all
    return write_realistic_report(out, suite, cases, wall, tag, cfg, commit)


def realistic_case(cfg: Any, scene: str, work: Path, log=print) -> dict:
    """One scene: its scan (cached), then field, proposals and fit, scored; seconds per stage."""
    log(f"scene {scene}")
    scan_root, scan_s = scan_scene(cfg, scene, work, log)
    case = run_scene(cfg, scene, scan_root, work, log)
    case["seconds"] = {"scan": round(scan_s, 1), **case["seconds"]}
    return case


def family_rows(cases: list[dict]) -> list[list[Any]]:
    fams: dict[str, list[dict]] = {}
    for c in cases:
        for r in c["per_object"]:
            fams.setdefault(r["family"], []).append(r)
    rows = []
    for fam, rs in fams.items():
        f = [r for r in rs if r["found"]]
        rows.append([fam, len(rs), len(f), _ok(f, 2), _ok(f, 5), _median([r["translation_mm"] for r in f]),
                     _median([r["rotation_deg"] for r in f])])
    return rows


def _ok(found: list[dict], tol: float) -> int:
    return sum(1 for r in found if r["translation_mm"] <= tol and r["rotation_deg"] <= tol)


def write_realistic_report(out: Path, suite: Suite, cases: list[dict], wall_s: float, tag: str, cfg: Any,
                           commit: str | None = None) -> Path:
    """The summaries; ``commit``: the commit the cases ran at (the stamp's is the one at writing time)."""
    from fitngp.bench.paper import _device

    stamp = machine_stamp(_device())
    if commit:
        stamp["commit"] = commit
    rows = []
    for c in cases:
        f = [r for r in c["per_object"] if r["found"]]
        s = c["seconds"]
        rows.append([c["scene"], c["objects"], c["found"], c["wrong_model"], c["phantoms"], _ok(f, 2), _ok(f, 5),
                     _median([r["translation_mm"] for r in f]), _median([r["rotation_deg"] for r in f]),
                     _median(c["pair_translation_mm"]), _median(c["pair_rotation_deg"]),
                     c["field_steps"] if c["field_steps"] is not None else "-",
                     c["psnr"] if c["psnr"] is not None else "-",
                     c["occupied_fraction"] if c["occupied_fraction"] is not None else "-",
                     " / ".join(f"{s.get(k, 0):.0f}" for k in ("scan", "field", "propose", "fit"))])
    allf = [r for c in cases for r in c["per_object"] if r["found"]]
    n = sum(c["objects"] for c in cases)
    total = ["all", n, len(allf), sum(c["wrong_model"] for c in cases), sum(c["phantoms"] for c in cases),
             _ok(allf, 2), _ok(allf, 5), _median([r["translation_mm"] for r in allf]),
             _median([r["rotation_deg"] for r in allf]),
             _median([x for c in cases for x in c["pair_translation_mm"]]),
             _median([x for c in cases for x in c["pair_rotation_deg"]]), "", "", "",
             f"{wall_s / 60:.1f} min in all"]
    scenes_md = markdown_table(["scene", "objects", "found", "wrong model", "phantoms", "≤2mm/2°", "≤5mm/5°",
                                "abs mm", "abs °", "pair mm", "pair °", "field steps", "PSNR dB", "occupied",
                                "s: scan / field / propose / fit"], [*rows, total])
    fam_md = markdown_table(["family", "objects", "found", "≤2mm/2°", "≤5mm/5°", "abs mm", "abs °"],
                            family_rows(cases))
    cam = markdown_table(["scene", "camera pose error RMS mm", "RMS °", "phantoms on distractors",
                          "phantoms in empty space", "proposals"],
                         [[c["scene"], c["camera_error_rms_mm"] or "-", c["camera_error_rms_deg"] or "-",
                           c["phantoms_on_distractors"], c["phantoms_empty"],
                           c["proposals"] if c["proposals"] is not None else "-"] for c in cases])
    proto = (f"{len(suite.scenes)} scenes · {suite.views or 78} views of the cell's scan plan · {suite.width}×"
             f"{suite.height} · physically based renders at {suite.spp} spp (Mitsuba 3 scalar_rgb) · field budget "
             f"{suite.steps} steps (+{suite.local_steps} per local field, cap {suite.cap_s:g} s) · "
             + ("hand-eye from the suite's own calibration (the board on the mat, 20 poses, Tsai) · " if suite.calibrate
                else "the nominal hand-eye · ")
             + "config/realistic/cell.yaml")
    plot = _plot(out / f"realistic{tag}.png", cases)
    md = write_report(out, f"realistic{tag}", "fitngp bench realistic" + (f" ({tag[1:]})" if tag else ""), stamp,
                      [("Protocol", proto), ("Per scene", scenes_md), ("Per family", fam_md),
                       ("Camera poses and false positives", cam), ("Plot", f"![per scene]({plot.name})")],
                      {"suite": dataclasses.asdict(suite), "wall_s": round(wall_s, 1),
                       "cases": [{k: v for k, v in c.items()} for c in cases]})
    return md


def _plot(path: Path, cases: list[dict]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [c["scene"].split("_")[0] for c in cases]
    x = np.arange(len(cases))
    fig, ax = plt.subplots(figsize=(6.0, 3.4), dpi=110)
    found = [c["found"] for c in cases]
    ok5 = [_ok([r for r in c["per_object"] if r["found"]], 5) for c in cases]
    ax.bar(x - 0.3, [c["objects"] for c in cases], 0.2, label="objects", color="#bbbbbb")
    ax.bar(x - 0.1, found, 0.2, label="found")
    ax.bar(x + 0.1, ok5, 0.2, label="≤5 mm/5°")
    ax.bar(x + 0.3, [c["phantoms"] for c in cases], 0.2, label="phantoms")
    ax.set_xticks(x, names)
    ax.set_ylabel("count")
    ax.set_title("realistic suite: per scene")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
