"""Parts rest on the table: a fitted pose settled onto the table plane.

A part lying alone on the table touches it, in one of its stable resting poses. The field does
not say so by itself: its surface is soft, and under a part the table hides the bottom face, so
the fitness moves a part along the one direction it barely constrains. Measured on fresh fields
of the four M8 scenes (78 views each), every nut was fitted 0.7 mm too high and every lying bolt
0.4–0.7 mm too low; with ten views a nut came out tilted 10.5° and 2.2 mm high (docs/fit.md,
"Parts rest on the table").

:func:`settle_results` puts such a part back on the table:

- the stable resting poses of the model come from its convex hull
  (:func:`trimesh.poses.compute_stable_poses`): each one is an "up" direction in the model's
  frame, ``R_restᵀ e_z``;
- the fitted pose's up direction ``u = Rᵀ e_z`` is compared with them. A part with a symmetry
  axis is compared by the axis' tilt alone (the polar angle of ``u`` about the model's z): its
  spin about the axis is what the field and the views read, and a lying screw's hull has one
  resting facet every few degrees of spin, which would otherwise snap the spin to a facet;
- where the nearest resting pose is within ``fit.settle_tilt_deg`` and the part's lowest point is
  within ``fit.settle_max_m`` of the table plane, the pose is turned by the smallest rotation
  that makes its up direction the resting one (about the model's origin) and moved along z until
  its lowest point lies on the plane. Its position in x and y and its spin stay as fitted;
- a part closer than ``fit.settle_gap_m`` to another fitted part is left as it is: it may lean on
  it (a bolt whose head rests on a nut), and so is one higher above the table than
  ``fit.settle_max_m`` (it rests on something else).

The fit settles last, after the spin and the sense are read (settling keeps both); settled before
the spin as well, the realistic suite's rotation median was worse (docs/fit.md). The fitness and
margin stay those of the fitted pose; poses.json marks a settled result with its tilt and lift
(``settled``).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from fitngp.fitting.models import ObjectModel


def resting_ups(model: ObjectModel) -> np.ndarray:
    """(K, 3) unit "up" directions, in the model's frame, of the model's stable resting poses on a
    plane (cached in ``model.meta``)."""
    key = "resting_ups"
    if key not in model.meta:
        import trimesh

        poses, _ = trimesh.poses.compute_stable_poses(model.mesh, n_samples=1, threshold=0.0)
        ups = np.array([T[:3, :3].T @ np.array([0.0, 0.0, 1.0]) for T in poses], float).reshape(-1, 3)
        model.meta[key] = ups / np.maximum(np.linalg.norm(ups, axis=1, keepdims=True), 1e-12)
    return model.meta[key]


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        # opposite: a half-turn about any axis normal to a
        n = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        n /= np.linalg.norm(n)
        return 2.0 * np.outer(n, n) - np.eye(3)
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + K + K @ K * ((1.0 - c) / (s * s))


def resting_tilt(model: ObjectModel, R: np.ndarray) -> tuple[float, np.ndarray]:
    """(degrees to the nearest resting pose, the up direction in the model's frame there) for a
    part at rotation ``R``; for a part with a symmetry axis only the axis' tilt counts (module doc)."""
    ups = resting_ups(model)
    u = np.asarray(R, float).T @ np.array([0.0, 0.0, 1.0])
    if len(ups) == 0:
        return float("inf"), u
    sym = model.symmetry
    if sym.continuous or sym.order > 1:
        polar = np.arccos(np.clip(ups[:, 2], -1.0, 1.0))
        p0 = float(np.arccos(np.clip(u[2], -1.0, 1.0)))
        j = int(np.argmin(np.abs(polar - p0)))
        horiz = np.array([u[0], u[1], 0.0])
        n = float(np.linalg.norm(horiz))
        horiz = horiz / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
        target = np.sin(polar[j]) * horiz + np.array([0.0, 0.0, np.cos(polar[j])])
        return float(np.degrees(abs(polar[j] - p0))), target
    ang = np.degrees(np.arccos(np.clip(ups @ u, -1.0, 1.0)))
    j = int(np.argmin(ang))
    return float(ang[j]), ups[j]


def settle_pose(model: ObjectModel, base_T_obj: np.ndarray, table_z: float, max_tilt_deg: float,
                max_lift_m: float) -> tuple[np.ndarray, float, float] | None:
    """(the pose resting on the plane ``z = table_z``, the tilt turned in degrees, the lift in m),
    or None where the pose is farther from a resting one than ``max_tilt_deg`` or its lowest
    point farther from the plane than ``max_lift_m``."""
    T = np.asarray(base_T_obj, float)
    V = np.asarray(model.mesh.vertices, float)
    low = float((V @ T[:3, :3].T + T[:3, 3])[:, 2].min()) - table_z
    if abs(low) > max_lift_m:
        return None
    tilt, target = resting_tilt(model, T[:3, :3])
    if tilt > max_tilt_deg:
        return None
    u = T[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    R1 = T[:3, :3] @ _rotation_between(target, u)   # R1ᵀ e_z = target
    out = T.copy()
    out[:3, :3] = R1
    low1 = float((V @ R1.T + T[:3, 3])[:, 2].min())
    out[2, 3] += table_z - low1
    return out, tilt, float(out[2, 3] - T[2, 3])


def settle_results(results: list, models: list, table_z: float, cfg) -> dict:
    """Settle every result that rests alone on the table (module doc), in place; returns the
    report's ``settled`` entry: per result its tilt (deg) and lift (mm), or why it was left."""
    out: dict = {}
    surf = [models[r.model_index].points.astype(float) @ r.base_T_obj[:3, :3].T + r.base_T_obj[:3, 3]
            for r in results]
    trees = [cKDTree(s) for s in surf]
    for k, r in enumerate(results):
        m = models[r.model_index]
        gap = min((float(trees[k].query(s)[0].min()) for i, s in enumerate(surf) if i != k), default=np.inf)
        if gap < cfg.settle_gap_m:
            out[r.name] = {"left": f"touches another part ({gap * 1000:.1f} mm)"}
            continue
        got = settle_pose(m, r.base_T_obj, table_z, cfg.settle_tilt_deg, cfg.settle_max_m)
        if got is None:
            out[r.name] = {"left": "not resting on the table"}
            continue
        r.base_T_obj, tilt, lift = got
        r.extra["settled"] = {"tilt_deg": round(tilt, 2), "lift_mm": round(lift * 1000, 2)}
        out[r.name] = dict(r.extra["settled"])
    return out
