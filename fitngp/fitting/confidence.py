"""How sure the fit is of each object, and what the views have not seen well.

A fitted pose is trusted when four things agree (docs/fit.md, "Confidence"):

- the **margin** to the runner-up (another model, or the same model in another pose, at the same
  place): a small one means the field cannot tell them apart;
- the **fitness**: a model that explains the matter scores high;
- the **spin**: for a part with a discrete symmetry, whether its spin about the axis was read from
  the field or the views (``spin_observable``);
- the **coverage** of the model's discriminating surface by the captured views: every surface
  sample that a camera above the table could see is counted as seen well by a view when it lies in
  the image, faces the camera within ``coverage_max_angle_deg``, is not hidden by the model itself
  and a pixel covers at most ``coverage_max_mm_per_px`` there; a sample needs
  ``coverage_views`` such views. The discriminating surface is the spin-sensitive surface
  (:func:`fitngp.fitting.spin.spin_points`) and, where the runner-up is another model, the
  samples farther than 1 mm from the runner-up's surface (a socket screw's head against a bolt's).

``confidence = sigmoid(w · features)`` with weights calibrated on simulated runs against the truth
(the event: within 5 mm and 5°; docs/fit.md has the reliability curve). The per-sample deficits
(:class:`Coverage`) are what the next-best-view planner (:mod:`fitngp.cell.scan.nbv`) scores
candidate views by.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fitngp.camera import Intrinsics

FEATURES = ("bias", "margin", "fitness", "spin", "coverage", "coverage_disc")
"""The confidence's features, in the order of ``FitConfig.confidence_weights``."""


@dataclass
class Coverage:
    """How well the views saw a set of surface samples (base frame, m).

    ``points``/``normals`` (K, 3); ``weights`` (K,) how much each sample matters (discriminating
    samples weigh more); ``good`` (K,) views that saw each one well; ``need`` views wanted.
    """

    points: np.ndarray
    normals: np.ndarray
    weights: np.ndarray
    good: np.ndarray
    need: int
    disc: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))

    def fraction(self, mask: np.ndarray | None = None) -> float:
        """Weighted mean of min(1, good / need) over the samples (``mask``: a subset)."""
        w = self.weights if mask is None else self.weights * mask
        if w.sum() <= 0:
            return 1.0
        return float((w * np.minimum(self.good / self.need, 1.0)).sum() / w.sum())

    def deficits(self) -> np.ndarray:
        """(K,) weight × the share of the wanted views still missing: what a new view can add."""
        return self.weights * np.clip(1.0 - self.good / self.need, 0.0, 1.0)


def seen_well(points: np.ndarray, normals: np.ndarray, base_T_cam: np.ndarray, intr: Intrinsics,
              max_angle_deg: float, max_m_per_px: float, mesh=None, mesh_T_base: np.ndarray | None = None,
              ) -> np.ndarray:
    """(K,) bool: which samples one camera sees well (in the image, facing it, fine enough,
    not hidden by ``mesh`` when given; ``mesh_T_base`` maps base points into the mesh's frame)."""
    T = np.asarray(base_T_cam, float)
    c = T[:3, 3]
    v = c - points
    dist = np.linalg.norm(v, axis=1)
    cos = np.einsum("ij,ij->i", normals, v) / np.maximum(dist, 1e-9)
    p_cam = (points - c) @ T[:3, :3]
    z = p_cam[:, 2]
    ok = (z > 0.02) & (cos >= np.cos(np.radians(max_angle_deg))) & (z / intr.fx <= max_m_per_px)
    u = intr.fx * p_cam[:, 0] / np.maximum(z, 1e-9) + intr.cx
    w = intr.fy * p_cam[:, 1] / np.maximum(z, 1e-9) + intr.cy
    ok &= (u >= 0) & (u < intr.width) & (w >= 0) & (w < intr.height)
    if mesh is not None and ok.any():
        M = np.eye(4) if mesh_T_base is None else mesh_T_base
        idx = np.nonzero(ok)[0]
        o = points[idx] @ M[:3, :3].T + M[:3, 3]
        n = normals[idx] @ M[:3, :3].T
        d = (c @ M[:3, :3].T + M[:3, 3]) - o
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        hit = mesh.ray.intersects_any(o + 2e-4 * n + 1e-4 * d, d)
        ok[idx[hit]] = False
    return ok


def _observable(points: np.ndarray, normals: np.ndarray, table_z: float | None) -> np.ndarray:
    """Samples a camera above the table could see at all: not on the table, not facing it."""
    ok = normals[:, 2] > -0.5
    if table_z is not None:
        ok &= points[:, 2] > table_z + 0.0008
    return ok


def object_coverage(model, base_T_obj: np.ndarray, poses: np.ndarray, intrinsics: list, cfg,
                    table_z: float | None = None, runner_up=None, runner_up_T: np.ndarray | None = None,
                    max_points: int = 600) -> Coverage:
    """The coverage of one fitted object's surface by the views ``poses`` (N, 4, 4) base_T_cam."""
    from fitngp.fitting.spin import spin_points

    P = np.asarray(model.points[:max_points], float)
    N = np.asarray(model.normals[:max_points], float)
    disc = np.zeros(len(P), bool)
    if not model.symmetry.continuous:
        Ps, Ns = spin_points(model, cfg)
        if len(Ps):
            Ps, Ns = Ps[: max_points // 2], Ns[: max_points // 2]
            P, N = np.vstack([P, Ps]), np.vstack([N, Ns])
            disc = np.concatenate([disc, np.ones(len(Ps), bool)])
    if runner_up is not None and runner_up_T is not None:
        # the samples where the runner-up's surface is not (> 1 mm away): what tells the two apart
        from scipy.spatial import cKDTree

        rel = np.linalg.inv(runner_up_T) @ base_T_obj
        q = P @ rel[:3, :3].T + rel[:3, 3]
        dist, _ = cKDTree(np.asarray(runner_up.points, float)).query(q)
        disc |= dist > 0.0015  # its samples are ~1 mm apart
    R, t = base_T_obj[:3, :3], base_T_obj[:3, 3]
    Pb, Nb = P @ R.T + t, N @ R.T
    obs = _observable(Pb, Nb, table_z)
    Pb, Nb, disc = Pb[obs], Nb[obs], disc[obs]
    good = np.zeros(len(Pb))
    obj_T_base = np.linalg.inv(base_T_obj)
    for T, K in zip(poses, intrinsics):
        good += seen_well(Pb, Nb, T, K, cfg.coverage_max_angle_deg, cfg.coverage_max_mm_per_px / 1000.0,
                          model.mesh, obj_T_base)
    weights = np.where(disc, 3.0, 1.0)
    return Coverage(Pb, Nb, weights, good, cfg.coverage_views, disc)


def features(result, cov: Coverage) -> np.ndarray:
    """The confidence's features of one result (:data:`FEATURES`)."""
    spin = 0.0 if result.spin_observable is False else 1.0
    disc = cov.fraction(cov.disc) if cov.disc.any() else cov.fraction()
    return np.array([1.0, min(max(result.margin, 0.0), 0.05) / 0.01, result.fitness, spin, cov.fraction(), disc])


def confidence(x: np.ndarray, weights) -> float:
    """sigmoid(w · x) in [0, 1]."""
    z = float(np.dot(np.asarray(weights, float), x))
    return float(1.0 / (1.0 + np.exp(-np.clip(z, -40, 40))))


def score_confidence(results: list, models: list, poses: np.ndarray, intrinsics: list, cfg,
                     table_z: float | None = None) -> dict[str, Coverage]:
    """Set ``r.confidence`` and ``r.confidence_features`` on every result; returns each one's coverage."""
    out = {}
    for r in results:
        m = models[r.model_index]
        ru = models[r.runner_up_model] if r.runner_up_model >= 0 else None
        cov = object_coverage(m, r.base_T_obj, poses, intrinsics, cfg, table_z, ru, r.runner_up_T)
        x = features(r, cov)
        r.confidence = round(confidence(x, cfg.confidence_weights), 4)
        r.confidence_features = {k: round(float(v), 4) for k, v in zip(FEATURES[1:], x[1:])}
        out[r.name] = cov
    return out


def region_coverage(lo: np.ndarray, hi: np.ndarray, poses: np.ndarray, intrinsics: list, cfg,
                    cell_m: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Cells of the search box's floor (``lo``/``hi`` base, m) and how many views saw each one well,
    looking down on it (an upward normal). Returns (centres (C, 3), good (C,))."""
    xs = np.arange(lo[0] + cell_m / 2, hi[0], cell_m)
    ys = np.arange(lo[1] + cell_m / 2, hi[1], cell_m)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    P = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, lo[2] + 0.003)], 1)
    N = np.tile([0.0, 0.0, 1.0], (len(P), 1))
    good = np.zeros(len(P))
    for T, K in zip(poses, intrinsics):
        good += seen_well(P, N, T, K, 75.0, cfg.coverage_max_mm_per_px / 1000.0 * 1.5)
    return P, good


def fit_weights(X: np.ndarray, y: np.ndarray, l2: float = 0.1, iterations: int = 50) -> np.ndarray:
    """Logistic regression (IRLS, L2 on every weight but the bias) of outcomes ``y`` (0/1) on
    features ``X`` (n, len(FEATURES)); the calibration behind ``fit.confidence_weights``."""
    X = np.asarray(X, float)
    y = np.asarray(y, float)
    w = np.zeros(X.shape[1])
    reg = np.full(X.shape[1], l2)
    reg[0] = 1e-6
    for _ in range(iterations):
        p = 1 / (1 + np.exp(-np.clip(X @ w, -40, 40)))
        g = X.T @ (p - y) + reg * w
        H = (X * (p * (1 - p))[:, None]).T @ X + np.diag(reg)
        step = np.linalg.solve(H, g)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    return w


def reliability(conf: np.ndarray, ok: np.ndarray, bins=(0.0, 0.5, 0.7, 0.8, 0.9, 0.95, 1.0001)) -> list[dict]:
    """The reliability curve: per confidence bin, how many results and what fraction were within."""
    conf, ok = np.asarray(conf, float), np.asarray(ok, bool)
    rows = []
    for a, b in zip(bins[:-1], bins[1:]):
        m = (conf >= a) & (conf < b)
        rows.append({"bin": f"{a:.2f}–{min(b, 1.0):.2f}", "n": int(m.sum()),
                     "mean_confidence": float(conf[m].mean()) if m.any() else None,
                     "within": float(ok[m].mean()) if m.any() else None})
    return rows
