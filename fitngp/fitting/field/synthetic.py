"""A tiny analytic scene for tests and quick benchmarks: a textured table plane and a sphere and
a box on it, ray-cast in numpy with supersampling. Writes a dataset with ground truth in the
same layout as the simulated cell (transforms.json, truth.json, truth/depth_XXXX.npy,
truth/mask_XXXX.png), with optional pose errors on the nominal poses.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fitngp.camera import Intrinsics
from fitngp.dataset import DatasetWriter
from fitngp.geometry import look_at, make_T
from fitngp.io import atomic_write_bytes, atomic_write_json

SPHERE_C = np.array([0.45, -0.02, 0.015])
SPHERE_R = 0.015
BOX_MIN = np.array([0.46, 0.01, 0.0])
BOX_MAX = np.array([0.49, 0.04, 0.02])


def _table_colour(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Graph paper: light paper with lines every 5 mm and a coarse checker tint."""
    fx = np.abs(((x * 200.0) % 1.0) - 0.5)
    fy = np.abs(((y * 200.0) % 1.0) - 0.5)
    line = np.clip((np.maximum(fx, fy) - 0.42) / 0.08, 0, 1)
    chk = ((np.floor(x * 40) + np.floor(y * 40)) % 2)
    base = np.stack([0.85 - 0.1 * chk, 0.82 + 0 * chk, 0.7 + 0.1 * chk], -1)
    return base * (1 - 0.5 * line[..., None])


def _sphere_colour(p: np.ndarray) -> np.ndarray:
    a = np.arctan2(p[..., 1] - SPHERE_C[1], p[..., 0] - SPHERE_C[0])
    s = (np.sin(a * 6) > 0).astype(float)
    return np.stack([0.8 * s + 0.1, 0.2 + 0.0 * s, 0.3 + 0.4 * (1 - s)], -1)


def _box_colour(p: np.ndarray) -> np.ndarray:
    return np.stack([0.1 + 0 * p[..., 0], 0.4 + 5 * (p[..., 2]), 0.8 + 0 * p[..., 0]], -1).clip(0, 1)


def cast(o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N,3) rays → colour (N,3), t (N,) to the first hit, id (N,) (0 table, 1 sphere, 2 box, -1 none)."""
    n = o.shape[0]
    t = np.full(n, np.inf)
    ident = np.full(n, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        tp = -o[:, 2] / d[:, 2]
    ok = (d[:, 2] < 0) & (tp > 0)
    t[ok] = tp[ok]
    ident[ok] = 0
    oc = o - SPHERE_C
    b = (oc * d).sum(1)
    c = (oc * oc).sum(1) - SPHERE_R ** 2
    disc = b * b - c
    ts = -b - np.sqrt(np.maximum(disc, 0))
    hs = (disc > 0) & (ts > 0) & (ts < t)
    t[hs] = ts[hs]
    ident[hs] = 1
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        ta = (BOX_MIN - o) * inv
        tb = (BOX_MAX - o) * inv
    tn = np.nanmax(np.minimum(ta, tb), 1)
    tf = np.nanmin(np.maximum(ta, tb), 1)
    hb = (tn <= tf) & (tn > 0) & (tn < t)
    t[hb] = tn[hb]
    ident[hb] = 2
    p = o + np.where(np.isfinite(t), t, 0)[:, None] * d
    col = np.zeros((n, 3))
    col[ident == 0] = _table_colour(p[ident == 0, 0], p[ident == 0, 1])
    col[ident == 1] = _sphere_colour(p[ident == 1])
    col[ident == 2] = _box_colour(p[ident == 2])
    col[ident == -1] = 0.5
    return col, t, ident


def hemisphere_poses(n: int, centre=(0.45, 0.0, 0.0), radius: float = 0.3, elevations=(40.0, 60.0, 80.0)) -> np.ndarray:
    per = [max(1, round(n * w)) for w in (0.4, 0.35, 0.25)][: len(elevations)]
    per[-1] = n - sum(per[:-1])
    out = []
    c = np.asarray(centre, float)
    for e, k in zip(elevations, per):
        for j in range(k):
            a = 2 * np.pi * j / k + np.radians(e)
            er = np.radians(e)
            eye = c + radius * np.array([np.cos(er) * np.cos(a), np.cos(er) * np.sin(a), np.sin(er)])
            out.append(look_at(eye, c, (0, 0, 1)))
    return np.stack(out)


def perturb(poses: np.ndarray, translation_mm: float, rotation_deg: float, seed: int = 0) -> np.ndarray:
    """Nominal poses = true poses with a random SE(3) error per frame (camera frame)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    out = []
    for T in poses:
        dt = rng.normal(size=3)
        dt *= translation_mm * 1e-3 / max(float(np.linalg.norm(dt)), 1e-9)
        dr = rng.normal(size=3)
        dr *= np.radians(rotation_deg) / max(np.linalg.norm(dr), 1e-9)
        out.append(T @ make_T(Rotation.from_rotvec(dr).as_matrix(), dt))
    return np.stack(out)


def write_scene(out_dir: str | Path, n_views: int = 16, width: int = 80, height: int = 60, fov_deg: float = 50.0,
                supersample: int = 2, pose_error_mm: float = 0.0, pose_error_deg: float = 0.0,
                seed: int = 0) -> Path:
    """Render the analytic scene into a dataset folder; returns it."""
    out_dir = Path(out_dir)
    f = 0.5 * width / np.tan(np.radians(fov_deg) / 2)
    K = Intrinsics(f, f, (width - 1) / 2, (height - 1) / 2, width, height)
    true_poses = hemisphere_poses(n_views)
    nominal = perturb(true_poses, pose_error_mm, pose_error_deg, seed) if (pose_error_mm or pose_error_deg) \
        else true_poses
    w = DatasetWriter(out_dir, K, {"scene": "analytic"})
    s = supersample
    u, v = np.meshgrid(np.arange(width * s), np.arange(height * s))
    uu = (u + 0.5) / s - 0.5
    vv = (v + 0.5) / s - 0.5
    dc = np.stack([(uu - K.cx) / K.fx, (vv - K.cy) / K.fy, np.ones_like(uu)], -1).reshape(-1, 3)
    dc /= np.linalg.norm(dc, axis=1, keepdims=True)
    uc, vc = np.meshgrid(np.arange(width), np.arange(height))
    dcc = np.stack([(uc - K.cx) / K.fx, (vc - K.cy) / K.fy, np.ones_like(uc, dtype=float)], -1).reshape(-1, 3)
    zc = 1.0 / np.linalg.norm(dcc, axis=1)
    dcc = dcc * zc[:, None]
    cams = []
    import cv2

    for i, T in enumerate(true_poses):
        d = dc @ T[:3, :3].T
        o = np.broadcast_to(T[:3, 3], d.shape)
        col, _, _ = cast(o, d)
        img = col.reshape(height, s, width, s, 3).mean((1, 3)) if s > 1 else col.reshape(height, width, 3)
        w.add((img.clip(0, 1) * 255 + 0.5).astype(np.uint8), nominal[i], i)
        dd = dcc @ T[:3, :3].T
        _, t, ident = cast(np.broadcast_to(T[:3, 3], dd.shape), dd)
        depth = (t * zc).reshape(height, width).astype(np.float32)
        (out_dir / "truth").mkdir(exist_ok=True)
        import io

        buf = io.BytesIO()
        np.save(buf, depth)
        atomic_write_bytes(out_dir / "truth" / f"depth_{i:04d}.npy", buf.getvalue())
        ok, png = cv2.imencode(".png", np.clip(ident, 0, 255).reshape(height, width).astype(np.uint8))
        atomic_write_bytes(out_dir / "truth" / f"mask_{i:04d}.png", png.tobytes())
        cams.append({"view_index": i, "base_T_cam": T.tolist()})
    atomic_write_json(out_dir / "truth.json", {
        "scene": "analytic", "table_z": 0.0, "cameras": cams,
        "objects": [{"name": "sphere", "model": "sphere", "symmetry": "none",
                     "base_T_obj": make_T(np.eye(3), SPHERE_C).tolist()},
                    {"name": "box", "model": "box", "symmetry": "none",
                     "base_T_obj": make_T(np.eye(3), (BOX_MIN + BOX_MAX) / 2).tolist()}],
        "sim": {"analytic": True}})
    return out_dir
