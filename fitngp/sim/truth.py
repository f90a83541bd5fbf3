"""Ground truth of simulated datasets, and rendering whole datasets from a scene.

``DATASET/truth.json`` (docs/dev/CONTRACTS.md)::

    {"frame": "base", "units": "m", "camera_axes": "opencv",
     "scene": name, "objects": [{"name", "model", "base_T_obj", "symmetry", "material"}],
     "cameras": [{"view_index", "base_T_cam"}],   # TRUE poses, OpenCV axes
     "table_z": z, "centre": [x, y], "seed": s, "sim": {...}}

plus per view ``truth/depth_XXXX.npy`` (float32 z-depth, m, inf where nothing) and
``truth/mask_XXXX.png`` (uint16 instance id: 0 table, i+1 objects[i]).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fitngp.camera import Intrinsics
from fitngp.geometry import look_at
from fitngp.io import atomic_write_bytes, atomic_write_json
from fitngp.sim.config import RenderConfig
from fitngp.sim.scene import Scene


class TruthWriter:
    """Writes truth.json and the per-view depth and mask files, atomically, view by view."""

    def __init__(self, root: str | Path, scene: Scene, sim: dict[str, Any] | None = None):
        self.root = Path(root)
        self.scene = scene
        self.sim = dict(sim or {})
        self.cameras: dict[int, list] = {}
        tj = self.root / "truth.json"
        if tj.is_file():  # resume: keep the views already written
            import json

            old = json.loads(tj.read_text(encoding="utf-8"))
            self.cameras = {int(c["view_index"]): c["base_T_cam"] for c in old.get("cameras", [])}

    def add(self, view_index: int, base_T_cam: np.ndarray, depth: np.ndarray | None = None,
            mask: np.ndarray | None = None) -> None:
        """Record view ``view_index``'s TRUE camera pose (and its depth and mask when given)."""
        import cv2

        if depth is not None:
            buf = _npy_bytes(np.asarray(depth, np.float32))
            atomic_write_bytes(self.root / "truth" / f"depth_{view_index:04d}.npy", buf)
        if mask is not None:
            ok, png = cv2.imencode(".png", np.asarray(mask, np.uint16))
            if not ok:
                raise OSError(f"{self.root}: could not encode the mask of view {view_index}")
            atomic_write_bytes(self.root / "truth" / f"mask_{view_index:04d}.png", png.tobytes())
        self.cameras[int(view_index)] = np.asarray(base_T_cam, float).tolist()
        self.flush()

    def flush(self) -> None:
        doc = {"frame": "base", "units": "m", "camera_axes": "opencv", **self.scene.as_truth(),
               "cameras": [{"view_index": k, "base_T_cam": self.cameras[k]} for k in sorted(self.cameras)],
               "sim": self.sim}
        atomic_write_json(self.root / "truth.json", doc)


def _npy_bytes(a: np.ndarray) -> bytes:
    import io

    b = io.BytesIO()
    np.save(b, a)
    return b.getvalue()


def load_truth(root: str | Path) -> dict[str, Any]:
    """truth.json of a simulated dataset, with 4×4 arrays as numpy."""
    import json

    from fitngp.errors import InputError

    p = Path(root) / "truth.json" if Path(root).is_dir() else Path(root)
    if not p.is_file():
        raise InputError(f"{p}: no ground truth here (truth.json is written only for simulated datasets)")
    d = json.loads(p.read_text(encoding="utf-8"))
    for o in d.get("objects", []):
        o["base_T_obj"] = np.asarray(o["base_T_obj"], float)
    for c in d.get("cameras", []):
        c["base_T_cam"] = np.asarray(c["base_T_cam"], float)
    return d


def read_truth_view(root: str | Path, view_index: int) -> tuple[np.ndarray, np.ndarray]:
    """(depth (H, W) float32 m, mask (H, W) uint16) of one view of a simulated dataset."""
    import cv2

    root = Path(root)
    depth = np.load(root / "truth" / f"depth_{view_index:04d}.npy")
    mask_path = root / "truth" / f"mask_{view_index:04d}.png"
    mask = cv2.imread(str(mask_path), cv2.IMREAD_UNCHANGED)
    if mask is None:
        raise FileNotFoundError(f"no readable mask at {mask_path}")
    return depth, mask


def hemisphere_look_at_poses(centre: Sequence[float] | np.ndarray, radius: float, n: int,
                             min_elevation_deg: float = 35.0, max_elevation_deg: float = 85.0, seed: int | None = None,
                             jitter_m: float = 0.0) -> list[np.ndarray]:
    """``n`` camera poses (``base_T_cam``, OpenCV axes) on a hemisphere of ``radius`` (m) around
    ``centre`` (3,), all looking at it: rings from ``max`` down to ``min`` elevation, evenly spread in
    azimuth (golden-angle), a view's "up" toward +x of the base (away from a robot at the origin).
    ``jitter_m`` > 0 moves each look-at target by up to that much (seeded), as a real scan does."""
    c = np.asarray(centre, float)
    rng = np.random.default_rng(seed)
    poses = []
    for i in range(n):
        f = (i + 0.5) / n
        el = np.radians(max_elevation_deg + (min_elevation_deg - max_elevation_deg) * f)
        az = i * 2.399963229728653
        eye = c + radius * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        target = c + (rng.uniform(-jitter_m, jitter_m, 3) * [1, 1, 0.3] if jitter_m > 0 else 0.0)
        poses.append(look_at(eye, target, up_hint=(1.0, 0.0, 0.0)))
    return poses


def render_dataset(scene: Scene, true_poses: Sequence[np.ndarray], out_dir: str | Path, intrinsics: Intrinsics,
                   believed_poses: Sequence[np.ndarray] | None = None, render_cfg: RenderConfig | None = None,
                   seed: int = 0, write_truth_maps: bool = True, sim_info: dict[str, Any] | None = None,
                   progress: Any = None, workers: int = 1) -> Path:
    """Render ``scene`` from every TRUE pose and write a full dataset to ``out_dir``:
    ``transforms.json`` + ``images/`` (with the BELIEVED poses, default the true ones) and the
    ground truth (truth.json, depth and mask per view). ``intrinsics`` are the TRUE camera's and
    are written as the believed ones too. Noise is seeded by ``seed`` (view i uses ``[seed, i]``, so
    the result does not depend on ``workers``). ``progress(i, n)`` is called after each view.
    ``workers`` > 1 renders in that many processes (each builds its own Embree scene); the files
    are written here, in view order. Returns the dataset folder."""
    from fitngp.dataset import DatasetWriter

    true_poses = [np.asarray(T, float) for T in true_poses]
    believed = true_poses if believed_poses is None else [np.asarray(T, float) for T in believed_poses]
    if len(believed) != len(true_poses):
        raise ValueError(f"believed_poses has {len(believed)} poses for {len(true_poses)} true poses")
    out = Path(out_dir)
    cfg = render_cfg or RenderConfig()
    writer = DatasetWriter(out, intrinsics, meta={"scene": scene.name, "simulated": True})
    truth = TruthWriter(out, scene, {"render": {"supersample": cfg.supersample, "noise_std": cfg.noise_std,
                                                "shadows": cfg.shadows, "specular": cfg.specular},
                                     "seed": seed, **(sim_info or {})})
    def write(i: int, res: Any) -> None:
        writer.add(res.rgb, believed[i], i)
        truth.add(i, true_poses[i], res.depth if write_truth_maps else None, res.mask if write_truth_maps else None)
        if progress is not None:
            progress(i + 1, len(true_poses))

    if workers <= 1 or len(true_poses) < 2:
        renderer = make_renderer(scene, cfg)
        for i, T_true in enumerate(true_poses):
            write(i, renderer.render(T_true, intrinsics, np.random.default_rng([seed, i])))
        return out
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    ctx = multiprocessing.get_context("spawn")  # no fork of a process that may hold threads
    with ProcessPoolExecutor(min(workers, len(true_poses)), mp_context=ctx, initializer=_worker_init,
                             initargs=(scene, cfg)) as ex:
        jobs = [ex.submit(_worker_render, T, intrinsics, seed, i) for i, T in enumerate(true_poses)]
        for i, job in enumerate(jobs):
            write(i, job.result())
    return out


_WORKER: dict[str, Any] = {}


def make_renderer(scene: Scene, cfg: RenderConfig) -> Any:
    """The renderer ``cfg.engine`` names: the ray caster, or the physically based path (Mitsuba)."""
    if cfg.engine == "pbr":
        from fitngp.sim.pbr import PbrRenderer

        return PbrRenderer(scene, cfg)
    from fitngp.sim.render import Renderer

    return Renderer(scene, cfg)


def _worker_init(scene: Scene, cfg: RenderConfig) -> None:
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _WORKER["renderer"] = make_renderer(scene, cfg)


def _worker_render(T: np.ndarray, K: Intrinsics, seed: int, i: int) -> Any:
    res = _WORKER["renderer"].render(T, K, np.random.default_rng([seed, i]))
    res.linear = None  # not needed by the writer; halves what crosses the process boundary
    return res
