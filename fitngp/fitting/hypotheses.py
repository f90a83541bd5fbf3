"""Initial pose hypotheses: rotations spread evenly over SO(3), translations at the proposal.

Rotations come from a super-Fibonacci spiral (M. Alexa, "Super-Fibonacci Spirals: Fast,
Low-Discrepancy Sampling of SO(3)", CVPR 2022): deterministic, any count, near-uniform.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

_PHI = np.sqrt(2.0)
_PSI = 1.533751168755204288118041


def super_fibonacci_quaternions(n: int) -> np.ndarray:
    """(n, 4) unit quaternions (x, y, z, w), evenly spread over SO(3), deterministic."""
    s = np.arange(n, dtype=float) + 0.5
    t = s / n
    r = np.sqrt(t)
    R = np.sqrt(1.0 - t)
    alpha = 2.0 * np.pi * s / _PHI
    beta = 2.0 * np.pi * s / _PSI
    q = np.stack([r * np.sin(alpha), r * np.cos(alpha), R * np.sin(beta), R * np.cos(beta)], axis=1)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def rotation_hypotheses(n: int) -> np.ndarray:
    """(n, 3, 3) rotations of the super-Fibonacci set."""
    return Rotation.from_quat(super_fibonacci_quaternions(n)).as_matrix()


def covering_radius_deg(R: np.ndarray, probes: int = 4000, seed: int = 0) -> float:
    """Largest angle from a random rotation to its nearest hypothesis (how even the set is), deg."""
    Q = Rotation.random(probes, random_state=seed).as_matrix()
    tr = np.einsum("pji,hji->ph", Q, R)  # trace(Qᵀ R) for every pair
    c = np.clip((tr.max(axis=1) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)).max())


def symmetric_distance_deg(symmetry, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(len A, len B) symmetry-aware angles between rotations A (a, 3, 3) and B (b, 3, 3), deg:
    min over the group's elements S of ∠(A S, B); for a continuous symmetry the angle between the
    z axes (as lines where it has the flip), as :meth:`~fitngp.fitting.symmetry.Symmetry.rotation_error_deg`."""
    A = np.asarray(A, float)
    B = np.asarray(B, float)
    if symmetry.continuous:
        c = np.einsum("ai,bi->ab", A[:, :, 2], B[:, :, 2])
        c = np.abs(c) if symmetry.has_flip else c
        return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
    G = symmetry.elements()
    # trace(Bᵀ A S) = Σ_kj B_kj (A S)_kj: one matrix product over the flattened 3×3s
    AS = np.einsum("akj,gjl->agkl", A, G).reshape(len(A) * len(G), 9)
    tr = (AS @ B.reshape(len(B), 9).T).reshape(len(A), len(G), len(B)).max(1)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


_SYMMETRIC: dict[tuple[int, str], np.ndarray] = {}


def _spread(D: np.ndarray, spacing: float) -> list[int]:
    """Indices kept greedily, in order, of items whose distance (``D``, deg) to every one kept before
    is at least ``spacing``."""
    keep: list[int] = []
    for i in range(len(D)):
        if not keep or D[i, keep].min() >= spacing:
            keep.append(i)
    return keep


def symmetric_hypotheses(n: int, symmetry, probes: int = 4000) -> np.ndarray:
    """(H', 3, 3) the ``n`` super-Fibonacci rotations thinned for a model with ``symmetry``.

    A pose and its turns by the model's symmetry are the same pose, so of ``n`` rotations evenly
    over SO(3) a symmetric model needs only those that are far apart *up to the symmetry*. The
    set is thinned greedily (in spiral order) with the largest spacing whose symmetry-aware
    covering radius is still at most the full set's: the farthest any pose is from a hypothesis is
    not larger than before. 216 → 36 for a hex bolt (cyclic:6), 16 for a nut (dihedral:6), 23
    for a revolution solid; unchanged without symmetry. Deterministic (cached per process).
    """
    key = (int(n), str(symmetry.name))
    if key in _SYMMETRIC:
        return _SYMMETRIC[key]
    R = rotation_hypotheses(n)
    if symmetry.kind == "none" or (symmetry.order <= 1 and not symmetry.continuous and not symmetry.has_flip):
        _SYMMETRIC[key] = R
        return R
    probe = Rotation.random(probes, random_state=0).as_matrix()
    plain = np.degrees(np.arccos(np.clip((np.einsum("pji,hji->ph", probe, R).max(1) - 1.0) / 2.0, -1.0, 1.0))).max()
    D = symmetric_distance_deg(symmetry, R, R)
    to_probe = symmetric_distance_deg(symmetry, probe, R)
    chosen = R
    for spacing in np.arange(45.0, 0.0, -1.0):
        keep = _spread(D, spacing)
        if to_probe[:, keep].min(1).max() <= plain + 1e-9:
            chosen = R[keep]
            break
    _SYMMETRIC[key] = chosen
    return chosen


def resting_hypotheses(model, yaw_sweep_m: float, min_probability: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotations of ``model`` resting on a horizontal table, and where its origin then sits.

    A part on a table lies in one of a few resting poses (the faces of its convex hull that its
    centre of mass stands over: ``trimesh.poses.compute_stable_poses``, quasi-static, kept where
    their probability is at least ``min_probability``), turned by any angle about the vertical.
    For a large part the even set over SO(3) is too coarse (37° between neighbours moves a 150 mm
    plate's rim by 55 mm, beyond where the optimiser is drawn in); these hypotheses cover the
    resting poses exactly and the turn in steps that move the rim by ``yaw_sweep_m``.

    Returns ``(R, o)``: (H, 3, 3) rotations (model → base) and (H, 3) the origin's offset, m, from
    the point on the table under the part's middle (z: its height above the table). Cached in
    ``model.meta``.
    """
    import trimesh

    key = ("resting", float(yaw_sweep_m), float(min_probability))
    if key in model.meta:
        return model.meta[key]
    T, prob = trimesh.poses.compute_stable_poses(model.mesh, n_samples=1, threshold=0.0)
    # a solid of revolution lying on its side stands on one of many hull facets around its axis,
    # each unlikely alone: all of them (they are one pose up to its symmetry, kept once below)
    least = 0.0 if model.symmetry.continuous else min_probability
    T = [t for t, p in zip(T, prob) if p >= least] or [T[int(np.argmax(prob))]]
    step = min(np.pi / 4, yaw_sweep_m / max(model.radius, 1e-6))
    yaws = np.arange(0.0, 2.0 * np.pi - 1e-9, 2.0 * np.pi / max(8, int(np.ceil(2.0 * np.pi / step))))
    Rz = Rotation.from_euler("z", yaws[:, None]).as_matrix()
    R = np.einsum("yij,sjk->syik", Rz, np.stack([t[:3, :3] for t in T])).reshape(-1, 3, 3)
    # one of each pose up to the model's symmetry (a revolution solid's turns are one pose)
    R = R[_spread(symmetric_distance_deg(model.symmetry, R, R), 0.5 * np.degrees(step))]
    v = np.einsum("hij,nj->hni", R, np.asarray(model.mesh.vertices, float))
    lo, hi = v.min(1), v.max(1)
    o = np.stack([-(lo[:, 0] + hi[:, 0]) / 2, -(lo[:, 1] + hi[:, 1]) / 2, -lo[:, 2]], axis=1)
    model.meta[key] = (R, o)
    return R, o
