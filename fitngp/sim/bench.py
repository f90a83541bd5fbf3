"""Render-time benchmark of a simulated scan (not a test): ``python -m fitngp.sim.bench``.

Renders a hemisphere scan of a built-in scene at the given resolution with the default
RenderConfig (3×3 supersampling of objects and shadows, analytic anti-aliasing of the table,
specular shading, soft shadows, noise) and prints seconds per view and for the whole scan.
``--workers 2`` splits the views over processes (one Embree scene per process).
"""

from __future__ import annotations

import argparse
import os
import time


def _render_chunk(args: tuple) -> float:
    """Render one worker's share of the views; returns the seconds spent rendering."""
    import numpy as np

    from fitngp.sim.config import RenderConfig
    from fitngp.sim.render import Renderer
    from fitngp.sim.scene import load_scene
    from fitngp.sim.world import sim_intrinsics

    scene_name, poses, width, height, supersample = args
    r = Renderer(load_scene(scene_name), RenderConfig(supersample=supersample))
    K = sim_intrinsics(width, height)
    t0 = time.perf_counter()
    for i, T in enumerate(poses):
        r.render(T, K, np.random.default_rng(i))
    return time.perf_counter() - t0


def bench_render(scene: str = "default", views: int = 78, width: int = 640, height: int = 480,
                 workers: int = 1, supersample: int = 3, radius: float = 0.3) -> dict:
    """Wall time of rendering ``views`` views; returns the figures as a dict."""
    from fitngp.sim.scene import load_scene
    from fitngp.sim.truth import hemisphere_look_at_poses

    sc = load_scene(scene)
    poses = hemisphere_look_at_poses(sc.centre3, radius, views, jitter_m=0.01, seed=0)
    import resource

    def cpu() -> float:
        own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime

    c0 = cpu()
    t0 = time.perf_counter()
    if workers <= 1:
        _render_chunk((scene, poses, width, height, supersample))
    else:
        from concurrent.futures import ProcessPoolExecutor

        chunks = [poses[i::workers] for i in range(workers)]
        with ProcessPoolExecutor(workers) as ex:
            list(ex.map(_render_chunk, [(scene, c, width, height, supersample) for c in chunks]))
    total = time.perf_counter() - t0
    cpu_s = cpu() - c0
    return {"cpu_s": round(cpu_s, 2), "cpu_per_view_s": round(cpu_s / views, 3),
            "scene": scene, "views": views, "resolution": f"{width}x{height}", "supersample": supersample,
            "workers": workers, "total_s": round(total, 2), "per_view_s": round(total / views, 3)}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="default")
    p.add_argument("--views", type=int, default=78)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--supersample", type=int, default=3)
    a = p.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    print(bench_render(a.scene, a.views, a.width, a.height, a.workers, a.supersample))


if __name__ == "__main__":
    main()
