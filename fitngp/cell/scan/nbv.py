"""Next best views: where to look again for the objects the fit is unsure of.

A :class:`Target` is surface the views have not seen well enough: an unsure object's samples
weighted by what each still lacks (:meth:`fitngp.fitting.confidence.Coverage.deficits`), a
cluster no model explains, or a patch of the search box's floor few views saw. For each target,
candidate cameras look at its centre from a hemisphere around it (``rescan.elevations_deg`` ×
``rescan.azimuths`` at ``rescan.radii_m``, so lower and closer than the scan where the arm reaches).
A candidate is kept only where IK reaches it from the arm's home on the scan's branch and the pose
clears the table and the workspace box (the scan's own :func:`~fitngp.cell.scan.plan.solve_waypoints`
checks); it is scored by the share of the target's deficit it covers (the samples it sees well,
by the fit's own :func:`~fitngp.fitting.confidence.seen_well`). Views are picked round robin over the
targets in the caller's order (unsure objects first, least confident first; then unexplained
clusters; then badly seen floor), each target's best view per turn while it adds
``rescan.min_gain``; each pick lowers the deficits of every target it sees; at most
``rescan.views_per_target`` per target and ``rescan.max_views`` per round.

The tour is then planned by :func:`~fitngp.cell.scan.plan.plan_scan` with these views: the same
IK chain, ordering, ruckig segments and safety checks on every 2 ms sample as the scan, so a
rescan cannot take the arm anywhere a scan could not.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from fitngp.camera import Intrinsics
from fitngp.cell.scan.ik import IKSolver
from fitngp.cell.scan.plan import ScanPlan, nominal_tcp_T_cam, plan_scan, solve_waypoints
from fitngp.cell.scan.safety import Workspace
from fitngp.cell.scan.trajectory import motion_limits
from fitngp.cell.scan.viewpoints import _UP_HINTS, Viewpoint
from fitngp.geometry import look_at

ROUND_INDEX = 10000
"""Rescan round r's views are numbered ``ROUND_INDEX · r + k`` (the scan's are below 10000; k counts the
round's candidates over all its targets), so the dataset, the truth and a resume name each view the
same way."""


@dataclass
class Target:
    """Surface to see better: ``points``/``normals`` (K, 3) base frame, m; ``deficit`` (K,) how much
    each sample still lacks; ``need`` views wanted per sample; ``reason`` for the operator."""

    name: str
    reason: str
    centre: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    deficit: np.ndarray
    need: int = 3

    @property
    def missing(self) -> float:
        return float(self.deficit.sum())


def sphere_target(name: str, reason: str, centre: np.ndarray, radius: float, table_z: float,
                  n: int = 200) -> Target:
    """Samples on the upper half of a sphere (a cluster nothing explains; a badly seen patch):
    every direction above the table counts as missing."""
    k = np.arange(n) + 0.5
    z = 1 - k / n                       # upper hemisphere, Fibonacci spiral
    r = np.sqrt(1 - z * z)
    phi = k * np.pi * (3 - np.sqrt(5))
    N = np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
    P = np.asarray(centre, float) + radius * N
    P[:, 2] = np.maximum(P[:, 2], table_z + 0.001)
    return Target(name, reason, np.asarray(centre, float), P, N, np.ones(n))


def candidate_views(target: Target, rescan, image_up: str, first_index: int) -> list[Viewpoint]:
    """Cameras looking at ``target.centre`` from its own hemisphere (``rescan`` config)."""
    up = np.asarray(_UP_HINTS[image_up], float)
    out: list[Viewpoint] = []
    for ring, elev in enumerate(rescan.elevations_deg):
        for j in range(rescan.azimuths):
            az = (360.0 / rescan.azimuths) * (j + 0.5 * (ring % 2))
            e, a = np.radians(elev), np.radians(az)
            d = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
            for radius in rescan.radii_m:
                hint = up if abs(float(d @ up)) < 0.999 else np.array([1.0, 0.0, 0.0])
                T = look_at(target.centre + radius * d, target.centre, hint)
                out.append(Viewpoint(first_index + len(out), ring, float(elev), float(az % 360.0), T))
    return out


def view_gain(view: Viewpoint, target: Target, intr: Intrinsics, max_angle_deg: float, max_m_per_px: float,
              ) -> np.ndarray:
    """(K,) which of the target's samples this view sees well."""
    from fitngp.fitting.confidence import seen_well

    return seen_well(target.points, target.normals, view.base_T_cam, intr, max_angle_deg, max_m_per_px)


@dataclass
class RescanPick:
    """The views chosen for a round and why: ``per_target`` name → view indices."""

    views: list[Viewpoint]
    per_target: dict[str, list[int]]
    candidates: int
    reachable: int


def choose_views(config, targets: list[Target], intr: Intrinsics, round_no: int) -> RescanPick:
    """Greedy next best views over every target's reachable candidates (see the module doc)."""
    rescan, fit = config.rescan, config.fit
    tcp_T_cam = nominal_tcp_T_cam(config)
    limits = motion_limits(config.arm)
    workspace = Workspace.from_cell(config.cell)
    ik = IKSolver(config.arm.model, limits.lower, limits.upper, max_joint_step=config.scan.ik_max_joint_step_rad)
    home = np.asarray(config.arm.home, float)
    base = ROUND_INDEX * round_no
    pool: list[tuple[int, Viewpoint]] = []   # (target, view) reachable
    n_cand = 0
    for ti, t in enumerate(targets):
        cands = candidate_views(t, rescan, config.scan.image_up, base + n_cand)
        n_cand += len(cands)
        if n_cand >= ROUND_INDEX:
            raise ValueError(f"rescan: {n_cand} candidate views in a round; lower rescan.azimuths, "
                             "rescan.elevations_deg or rescan.radii_m")
        for v in cands:
            # each candidate alone from the home pose: the tour's chain re-checks them in order
            ok, _ = solve_waypoints([v], ik, tcp_T_cam, home, workspace, config.arm.model)
            if ok:
                pool.append((ti, v))
    seen = {k: view_gain(v, targets[ti], intr, fit.coverage_max_angle_deg, fit.coverage_max_mm_per_px / 1000.0)
            for k, (ti, v) in enumerate(pool)}
    deficit = [t.deficit.copy() for t in targets]
    per: dict[str, list[int]] = {t.name: [] for t in targets}
    picked: list[Viewpoint] = []
    used: set[int] = set()
    # round robin in the targets' order (the caller's priority: unsure objects first), each turn
    # the target's best view by what it adds; a view may serve several targets, and each pick
    # lowers the deficits of every target it sees
    progress = True
    while len(picked) < rescan.max_views and progress:
        progress = False
        for ti, t in enumerate(targets):
            if len(picked) >= rescan.max_views or len(per[t.name]) >= rescan.views_per_target:
                continue
            best, best_gain = -1, 0.0
            for k, (tj, _v) in enumerate(pool):
                if k in used or tj != ti:
                    continue
                g = float(np.minimum(deficit[ti], seen[k] / t.need).sum()) / max(t.deficit.sum(), 1e-9)
                if g > best_gain:
                    best, best_gain = k, g
            if best < 0 or best_gain < rescan.min_gain:
                continue
            v = pool[best][1]
            used.add(best)
            for tj, u in enumerate(targets):  # what this view shows of the other targets counts too
                if tj == ti:
                    deficit[tj] = np.clip(deficit[tj] - seen[best] / u.need, 0.0, None)
                else:
                    also = view_gain(v, u, intr, fit.coverage_max_angle_deg, fit.coverage_max_mm_per_px / 1000.0)
                    deficit[tj] = np.clip(deficit[tj] - also / u.need, 0.0, None)
            per[t.name].append(v.index)
            picked.append(v)
            progress = True
    # ring by elevation for the tour's order (highest first, as the scan)
    rings = sorted({v.elevation_deg for v in picked}, reverse=True)
    picked = [replace(v, ring=rings.index(v.elevation_deg)) for v in picked]
    return RescanPick(picked, per, n_cand, len(pool))


def plan_rescan(config, views: list[Viewpoint], start_q: np.ndarray, skip_views=()) -> ScanPlan:
    """The round's tour: :func:`~fitngp.cell.scan.plan.plan_scan` on ``views`` (the scan's IK chain,
    order, ruckig segments and every safety check), with ``min_views`` 1 (a round may need one view)."""
    cfg = replace(config, scan=replace(config.scan, min_views=1))
    return plan_scan(cfg, start_q, skip_views=skip_views, views=views)


def views_to_json(views: list[Viewpoint]) -> list[dict]:
    return [{"index": v.index, "ring": v.ring, "elevation_deg": v.elevation_deg, "azimuth_deg": v.azimuth_deg,
             "base_T_cam": np.asarray(v.base_T_cam, float).tolist()} for v in views]


def views_from_json(entries: list[dict]) -> list[Viewpoint]:
    return [Viewpoint(int(e["index"]), int(e["ring"]), float(e["elevation_deg"]), float(e["azimuth_deg"]),
                      np.asarray(e["base_T_cam"], float)) for e in entries]
