"""The fit's workflow on a trained field: propose → fit → score, the one sequence that both
``fitngp fit`` (:mod:`fitngp.cli.fit`) and the cell's propose and fit stages
(:mod:`fitngp.cell.pipeline`) call.

Plain values in, plain values out: the fit's own :class:`~fitngp.fitting.config.FitConfig`, the
scan centre (where the camera looked, base frame, m) and the table height the cell believes; no
cell, driver or UI types.

    found = propose(field, fit_config, scan_centre, table_z)
    results, report = fit(field, catalogue, found.proposals, fit_config, found.table_z, views=views)
    score(results, truth, report, models)      # in simulation, against the ground truth
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from dataclasses import field as dc_field
from typing import Any

import numpy as np

from fitngp.fitting.config import FitConfig
from fitngp.fitting.fitness import beta_length
from fitngp.fitting.proposals import Proposal, estimate_table_z, propose_from_density


def table_height(field: Any, cfg: FitConfig, scan_centre: Sequence[float], table_z: float) -> float:
    """The table plane, m: the field's own (a trained field knows it), else the density's top
    slice near the scan centre (``cfg.table_from_density``), else ``table_z`` as configured."""
    known = getattr(field, "table_z", None)
    if known is not None:
        return float(known)
    table_z = float(table_z)
    if cfg.table_from_density:
        c = np.asarray(scan_centre, float)
        est = estimate_table_z(field, np.array([c[0] - 0.05, c[1] - 0.05, table_z - 0.02]),
                               np.array([c[0] + 0.05, c[1] + 0.05, table_z + 0.02]), 0.0005, beta_length(cfg))
        if est is not None:
            return est
    return table_z


def search_box(field: Any, cfg: FitConfig, scan_centre: Sequence[float],
               table_z: float) -> tuple[np.ndarray, np.ndarray]:
    """Where to look for objects: around the scan centre, from the table up, inside the field's box."""
    c = np.asarray(scan_centre, float)
    lo = np.array([c[0] - cfg.search_half_xy_m, c[1] - cfg.search_half_xy_m, table_z])
    hi = np.array([c[0] + cfg.search_half_xy_m, c[1] + cfg.search_half_xy_m, table_z + cfg.search_height_m])
    box = getattr(field, "box", None)
    if box is not None:
        lo = np.maximum(lo, np.asarray(box[0], float))
        hi = np.minimum(hi, np.asarray(box[1], float))
    return lo, hi


@dataclass
class Proposals:
    """What :func:`propose` found: the table plane, the search box and the clusters above it
    (``specks``: those too small to be an object; ``floating``: those with nothing under them)."""

    table_z: float
    lo: np.ndarray
    hi: np.ndarray
    proposals: list[Proposal]
    specks: list[Proposal]
    floating: list[Proposal] = dc_field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {"table_z": self.table_z, "search_box": [self.lo.tolist(), self.hi.tolist()],
                "proposals": [p.to_json() for p in self.proposals], "specks": [p.to_json() for p in self.specks],
                "floating": [p.to_json() for p in self.floating]}

    def ignored(self) -> str:
        """What was set aside, for the log: '' or ' (3 specks, 1 floating cluster ignored)'."""
        n, f = len(self.specks), len(self.floating)
        parts = [f"{n} speck{'s' * (n != 1)}"] if n else []
        parts += [f"{f} floating cluster{'s' * (f != 1)}"] if f else []
        return f" ({', '.join(parts)} ignored)" if parts else ""


def proposals_from_json(entries: list[dict[str, Any]]) -> list[Proposal]:
    """The proposals of :meth:`Proposals.to_json` (``proposals.json`` in a run folder) again."""
    return [Proposal(centre=np.asarray(p["centre_m"], float), extent=np.asarray(p["extent_m"], float),
                     volume_mm3=float(p.get("volume_mm3", 0.0)), source=p.get("source", "density"),
                     label=int(p.get("label", 0)),
                     seeds=np.asarray(p.get("seeds_m") or np.zeros((0, 3)), float).reshape(-1, 3))
            for p in entries]


def propose(field: Any, cfg: FitConfig, scan_centre: Sequence[float], table_z: float) -> Proposals:
    """Occupied clusters of the field's density above the table plane, in the search box (no
    learned detector). ``table_z``: the configured table height (see :func:`table_height`)."""
    import torch

    z = table_height(field, cfg, scan_centre, table_z)
    lo, hi = search_box(field, cfg, scan_centre, z)
    with torch.no_grad():
        props, small = propose_from_density(field, lo, hi, z, voxel=cfg.proposal_voxel_m,
                                            beta_len=beta_length(cfg), occupied=cfg.proposal_occupancy,
                                            clearance=cfg.table_clearance_m, min_volume_mm3=cfg.min_cluster_mm3,
                                            merge=cfg.proposal_merge_m, seeds=cfg.cluster_seeds)
    # parts rest on the table, or on a part they touch (then both are one cluster): a cluster whose
    # bottom is far above the table is a floater of the field (the box's top, near the cameras)
    floats = [cfg.max_float_m > 0 and p.centre[2] - 0.5 * p.extent[2] > z + cfg.max_float_m for p in props]
    return Proposals(z, lo, hi, [p for p, f in zip(props, floats) if not f], small,
                     [p for p, f in zip(props, floats) if f])


def why_nothing_found(field: Any, cfg: FitConfig, found: Proposals) -> str:
    """Why :func:`propose` found no cluster: the density above the table against what matter needs."""
    import torch

    from fitngp.fitting.bake import bake_density

    sigma, _ = bake_density(field, found.lo + [0, 0, cfg.table_clearance_m], found.hi, 0.002)
    need = -np.log(1 - cfg.proposal_occupancy) / beta_length(cfg)
    top = float(torch.quantile(sigma.flatten()[:: max(1, sigma.numel() // 1_000_000)], 0.999))
    return (f"no object found: the field's density above the table peaks at σ ≈ {top:.0f}/m (99.9th "
            f"percentile), matter needs σ > {need:.0f}/m (occupancy {cfg.proposal_occupancy} at "
            f"β_len {beta_length(cfg) * 1000:.1f} mm); the field is probably under-trained "
            f"(see its report.json: steps, PSNR) — train longer (--budget) or lower fit.proposal_occupancy")


def fit(field: Any, catalogue: Any, proposals: list[Proposal], cfg: FitConfig, table_z: float | None,
        views: Any = None, progress: Callable[[str, float], None] | None = None) -> tuple[list, dict[str, Any]]:
    """Every catalogue model at every proposal in one batch: ``(results, report)`` (see
    :func:`fitngp.fitting.optimise.fit_objects`). ``views``: the captured views
    (:class:`~fitngp.fitting.spin_views.PosedViews`) that read each spin, or None.

    ``progress(phase, fraction)``: the first pass reports ``bake`` and ``fit``; the passes after it,
    when they have clusters to fit again, report their own fraction from 0 to 1 as ``split`` and
    ``residual`` (minutes on a realistic scene: the caller's stop check in ``progress`` must reach
    them as it reaches the first pass)."""
    import torch

    from fitngp.fitting.optimise import fit_objects

    report: dict[str, Any] = {}
    with torch.no_grad():
        results = fit_objects(field, catalogue, proposals, cfg, progress=progress, table_z=table_z,
                              report=report, views=views)
        if cfg.split_seeds >= 2 and table_z is not None:
            results = _fit_split(field, catalogue, proposals, results, cfg, table_z, views, report,
                                 _as_phase(progress, "split"))
        if cfg.residual_min_mm3 > 0 and results and table_z is not None:
            results = _fit_residual(field, catalogue, proposals, results, cfg, table_z, views, report,
                                    _as_phase(progress, "residual"))
    return results, report


def _as_phase(progress: Callable[[str, float], None] | None, phase: str) -> Callable[[str, float], None] | None:
    """A later pass's progress: whatever its fit reports (bake, fit), as ``phase`` and its fraction."""
    if progress is None:
        return None
    return lambda _inner, frac: progress(phase, frac)


def _add_results(results: list, more: list, catalogue: Any, models: list, where: list, tag: str) -> list:
    """``results`` with those of ``more`` that the catalogue's counts allow (fittest first), each
    put back in its first-pass proposal (``where[i]``: the index of the proposal of the second
    pass's i-th) and marked ``extra[tag]``."""
    counts = ([e.count for e in catalogue.entries] if hasattr(catalogue, "entries") else [None] * len(models))
    used = [sum(r.model_index == k for r in results) for k in range(len(models))]
    for r in sorted(more, key=lambda r: -r.fitness):
        k = r.model_index
        if isinstance(counts[k], int) and used[k] >= counts[k]:
            continue
        used[k] += 1
        r.proposal = where[r.proposal] if 0 <= r.proposal < len(where) else -1
        r.extra[tag] = True
        results.append(r)
    return results


def _merge_reports(report: dict[str, Any], rep2: dict[str, Any], prefix: str) -> None:
    for k in ("spin_views", "settled", "flip_from_views", "model_from_views", "spin_deg"):
        if isinstance(rep2.get(k), dict):
            report.setdefault(k, {}).update({f"{prefix}:{n}": v for n, v in rep2[k].items()})


def _fit_split(field: Any, catalogue: Any, proposals: list[Proposal], results: list, cfg: FitConfig,
               table_z: float, views: Any, report: dict[str, Any],
               progress: Callable[[str, float], None] | None = None) -> list:
    """The clusters where the first pass accepted nothing, fitted again from their k-means seeds
    (``fit.split_seeds``): parts that touch, or a part beside matter that no model explains (a
    shim under a pulley and a spacer whose fields came out thin; the realistic suite's r5). The
    cluster-level checks (its volume, its coverage) withdrew everything there, so a part is taken
    on its own: fitness at least ``fit.residual_min_fitness``, clutter within ``fit.max_clutter``.
    What stays unexplained stays in ``report["unexplained"]``."""
    import time
    from dataclasses import replace

    from fitngp.fitting.optimise import fit_objects
    from fitngp.fitting.residual import split_proposals
    from fitngp.fitting.results import renumber

    t0 = time.perf_counter()
    found = split_proposals(field, proposals, results, table_z, cfg)
    entry: dict[str, Any] = {"clusters": [p for p, _ in found], "results": []}
    report["split"] = entry
    if found:
        rep2: dict[str, Any] = {}
        alone = replace(cfg, min_fitness=max(cfg.min_fitness, cfg.residual_min_fitness), cluster_seeds=cfg.split_seeds,
                        max_volume_ratio=float("inf"), min_coverage=0.0)
        more = fit_objects(field, catalogue, [c for _, c in found], alone, table_z=table_z, report=rep2, views=views,
                           progress=progress)
        models = catalogue.models if hasattr(catalogue, "models") else list(catalogue)
        results = _add_results(results, more, catalogue, models, [p for p, _ in found], "from_split")
        _merge_reports(report, rep2, "split")
        explained = {r.proposal for r in results if r.extra.get("from_split")}
        report["unexplained"] = [u for u in report.get("unexplained", []) if u.get("proposal") not in explained]
    renumber(results)
    entry["results"] = [r.name for r in results if r.extra.get("from_split")]
    entry["seconds"] = round(time.perf_counter() - t0, 2)
    report.setdefault("seconds", {})["split"] = entry["seconds"]
    return results


def _fit_residual(field: Any, catalogue: Any, proposals: list[Proposal], results: list, cfg: FitConfig,
                  table_z: float, views: Any, report: dict[str, Any],
                  progress: Callable[[str, float], None] | None = None) -> list:
    """The second pass (:mod:`fitngp.fitting.residual`): the fit again on the matter the accepted
    parts leave in their clusters; the results of both, named again in order."""
    import time
    from dataclasses import replace

    from fitngp.fitting.optimise import fit_objects
    from fitngp.fitting.residual import ExplainedAway, residual_proposals
    from fitngp.fitting.results import renumber

    t0 = time.perf_counter()
    models = catalogue.models if hasattr(catalogue, "models") else list(catalogue)
    residual = ExplainedAway(field, [(models[r.model_index], r.base_T_obj) for r in results], cfg.residual_gap_m)
    found = residual_proposals(residual, proposals, results, table_z, cfg)
    entry: dict[str, Any] = {"clusters": [{"in_proposal": p, **c.to_json()} for p, c in found]}
    report["residual"] = entry
    if found:
        rep2: dict[str, Any] = {}
        strict = replace(cfg, min_fitness=max(cfg.min_fitness, cfg.residual_min_fitness))
        more = fit_objects(residual, catalogue, [c for _, c in found], strict, table_z=table_z, report=rep2,
                           views=views, progress=progress)
        results = _add_results(results, more, catalogue, models, [p for p, _ in found], "from_residual")
        # kept apart: what a part leaves is mostly its blur, in a cluster the first pass found
        # explained (fit.min_coverage); listed as unexplained, M8 scans gave the rescans fog to look at
        entry["unexplained"] = rep2.get("unexplained", [])
        _merge_reports(report, rep2, "residual")
    renumber(results)
    entry["results"] = [r.name for r in results if r.extra.get("from_residual")]
    entry["seconds"] = round(time.perf_counter() - t0, 2)
    report.setdefault("seconds", {})["residual"] = entry["seconds"]
    return results


def assess(results: list, models: list, dataset: Any, poses: Any, cfg: FitConfig, table_z: float | None,
           report: dict[str, Any]) -> dict[str, Any]:
    """Each result's confidence (:mod:`fitngp.fitting.confidence`) from its margin, fitness, spin and
    how well the dataset's views (at ``poses``, the field's refined ones, or the dataset's) cover
    its discriminating surface; ``report["confidence"]`` gets them. Returns each one's coverage."""
    from fitngp.fitting.confidence import score_confidence

    P = dataset.poses() if poses is None or len(poses) != len(dataset) else np.asarray(poses, float)
    covs = score_confidence(results, models, P, [f.intrinsics for f in dataset.frames], cfg, table_z)
    report["confidence"] = {r.name: {"confidence": r.confidence, **(r.confidence_features or {})} for r in results}
    return covs


def overlay_views(dataset: Any, count: int) -> list[int]:
    """The ``count`` views the overlays are drawn on: the most top-down one and others spread evenly
    over the scan (fewer when the scan has fewer views)."""
    n = len(dataset)
    picks = {reference_view(dataset)}
    spread = min(max(count - 1, 1), n)
    while len(picks) < min(count, n) and spread <= n:
        picks = {reference_view(dataset), *[int(round(k)) for k in np.linspace(0, n - 1, spread)]}
        spread += 1
    return sorted(picks)


def reference_view(dataset: Any) -> int:
    """The most top-down view of the scan (the highest camera)."""
    return int(np.argmax([f.base_T_cam[2, 3] for f in dataset.frames]))


def _in_model_frame(t: Any, model: Any) -> Any:
    """A true object whose model's mesh file is not canonical (a CAD export in its own frame) has
    its truth in the file's frame; the fit's results are in the model's canonical frame."""
    import copy

    F = getattr(model, "file_T_model", None)
    if F is None or np.array_equal(F, np.eye(4)):
        return t
    t = copy.copy(t)
    t.base_T_obj = model.from_file_frame(t.base_T_obj)
    t.symmetry = model.symmetry
    return t


def score(results: list, truth: list, report: dict[str, Any], models: dict[str, Any]) -> None:
    """Errors of every result matched to a true object (``r.error``: translation mm,
    symmetry-aware rotation deg) and the summary in ``report["truth"]``: found, wrong model,
    phantoms, medians and worst, the paper's pair errors, and the names missed and unmatched."""
    from fitngp.fitting.metrics import add_s_mm, match_to_truth, mssd_mm, relative_errors

    truth = [_in_model_frame(t, models.get(t.model)) for t in truth]
    pairs = match_to_truth([(r.model, r.base_T_obj) for r in results], [(t.model, t.base_T_obj) for t in truth])
    te, re, Te, Tt, syms = [], [], [], [], []
    per = []
    for ti, ei in pairs:
        t = truth[ti]
        if ei is None:
            per.append({"truth": t.name, "model": t.model, "found": None})
            continue
        r = results[ei]
        a = float(np.linalg.norm(r.base_T_obj[:3, 3] - t.base_T_obj[:3, 3]) * 1000)
        b = t.symmetry.rotation_error_deg(r.base_T_obj[:3, :3], t.base_T_obj[:3, :3])
        r.error = {"translation_mm": round(a, 4), "rotation_deg": round(b, 4)}
        extra = {"add_s_mm": round(add_s_mm(models[r.model], r.base_T_obj, t.base_T_obj), 4),
                 "mssd_mm": round(mssd_mm(models[r.model], r.base_T_obj, t.base_T_obj), 4)}
        te.append(a)
        re.append(b)
        Te.append(r.base_T_obj)
        Tt.append(t.base_T_obj)
        syms.append(t.symmetry)
        per.append({"truth": t.name, "model": t.model, "found": r.name, **r.error, **extra})
    matched = {ei for _, ei in pairs if ei is not None}
    # a result at a truth object's place with the wrong model
    wrong = sum(1 for k, r in enumerate(results) if k not in matched
                and any(np.linalg.norm(r.base_T_obj[:3, 3] - t.base_T_obj[:3, 3]) < 0.01 for t in truth))
    pm, pd = relative_errors(Te, Tt, syms)
    found_names = {p["found"] for p in per if p.get("found")}
    report["truth"] = {
        "objects": len(truth), "found": len(te), "wrong_model": wrong,
        "phantoms": len(results) - len(matched) - wrong,
        "median_translation_mm": float(np.median(te)) if te else float("nan"),
        "median_rotation_deg": float(np.median(re)) if re else float("nan"),
        "max_translation_mm": float(np.max(te)) if te else float("nan"),
        "max_rotation_deg": float(np.max(re)) if re else float("nan"),
        "pairs_median_mm": float(np.median(pm)) if len(pm) else float("nan"),
        "pairs_median_deg": float(np.median(pd)) if len(pd) else float("nan"),
        "pairs_mm": [round(float(x), 4) for x in pm], "pairs_deg": [round(float(x), 4) for x in pd],
        "per_object": per,
        "matched": len(found_names),
        "missed": [p["truth"] for p in per if not p.get("found")],
        "phantom_names": [r.name for r in results if r.name not in found_names],
    }
