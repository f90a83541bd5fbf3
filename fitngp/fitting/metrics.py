"""Pose errors against ground truth, symmetry-aware.

- translation error: distance between the model origins (the symmetry group fixes the origin,
  so it needs no symmetry handling), mm;
- rotation error: ``min_S ∠(R_est S, R_true)``, continuous groups analytically, degrees;
- ADD-S: mean distance from each estimated model point to the nearest true model point, mm;
- MSSD (BOP): ``min_S max_x ‖T_est S x − T_true x‖``, mm (continuous groups sampled every 1°);
- the paper's relative error: for every pair of objects (i, j) in a scene, the error of the
  relative pose (est_i⁻¹ est_j against true_i⁻¹ true_j), symmetry-aware on both objects; the
  median over all pairs is frame-free (the paper's ground truth was on graph paper, not in the
  robot frame).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from fitngp.fitting.models import ObjectModel
from fitngp.fitting.symmetry import Symmetry
from fitngp.geometry import invert


def add_s_mm(model: ObjectModel, T_est: np.ndarray, T_true: np.ndarray) -> float:
    """ADD-S (mean closest-point distance between the posed model point sets), mm."""
    P = model.points.astype(float)
    pe = P @ T_est[:3, :3].T + T_est[:3, 3]
    pt = P @ T_true[:3, :3].T + T_true[:3, 3]
    return float(cKDTree(pt).query(pe)[0].mean() * 1000.0)


def mssd_mm(model: ObjectModel, T_est: np.ndarray, T_true: np.ndarray, max_points: int = 640) -> float:
    """Maximum symmetry-aware surface distance (BOP), mm."""
    P = model.points[:max_points].astype(float)
    pt = P @ T_true[:3, :3].T + T_true[:3, 3]
    best = np.inf
    for S in model.symmetry.elements(continuous_steps=360):
        R = T_est[:3, :3] @ S
        pe = P @ R.T + T_est[:3, 3]
        best = min(best, float(np.linalg.norm(pe - pt, axis=1).max()))
    return best * 1000.0


def pair_error(T_est_i: np.ndarray, T_est_j: np.ndarray, T_true_i: np.ndarray, T_true_j: np.ndarray,
               sym_i: Symmetry, sym_j: Symmetry) -> tuple[float, float]:
    """(mm, deg) error of the pose of j relative to i, min over i's symmetries (j's: analytic)."""
    rel_e = invert(T_est_i) @ T_est_j
    rel_t = invert(T_true_i) @ T_true_j
    best = (np.inf, np.inf)
    for S in sym_i.elements(continuous_steps=360):
        # i's frame is known only up to S: est_i ~ est_i S, so rel_e ~ Sᵀ rel_e
        Re = S.T @ rel_e[:3, :3]
        te = S.T @ rel_e[:3, 3]
        terr = float(np.linalg.norm(te - rel_t[:3, 3]) * 1000.0)
        rerr = sym_j.rotation_error_deg(Re, rel_t[:3, :3])
        if terr + rerr < best[0] + best[1]:
            best = (terr, rerr)
    return best


def match_to_truth(est: list[tuple[str, np.ndarray]], truth: list[tuple[str, np.ndarray]],
                   max_distance_m: float = 0.02) -> list[tuple[int, int | None]]:
    """Pairs (truth index, estimate index or None): same model, nearest centres (Hungarian)."""
    pairs: list[tuple[int, int | None]] = []
    models = {m for m, _ in truth}
    used: set[int] = set()
    for model in sorted(models):
        ti = [k for k, (m, _) in enumerate(truth) if m == model]
        ei = [k for k, (m, _) in enumerate(est) if m == model]
        if not ei:
            pairs += [(k, None) for k in ti]
            continue
        D = np.array([[np.linalg.norm(truth[a][1][:3, 3] - est[b][1][:3, 3]) for b in ei] for a in ti])
        r, c = linear_sum_assignment(D)
        matched = {}
        for a, b in zip(r, c):
            if D[a, b] <= max_distance_m:
                matched[ti[a]] = ei[b]
                used.add(ei[b])
        pairs += [(k, matched.get(k)) for k in ti]
    return sorted(pairs)


def relative_errors(T_est: list[np.ndarray], T_true: list[np.ndarray], syms: list[Symmetry],
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(mm, deg) relative errors over all object pairs (i < j) of matched objects."""
    tm, rd = [], []
    for i in range(len(T_est)):
        for j in range(i + 1, len(T_est)):
            a, b = pair_error(T_est[i], T_est[j], T_true[i], T_true[j], syms[i], syms[j])
            tm.append(a)
            rd.append(b)
    return np.asarray(tm), np.asarray(rd)
