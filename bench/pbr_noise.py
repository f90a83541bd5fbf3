"""The physically based renderer's noise and speed: seconds a view and the error against a
high-sample reference, with and without the denoiser, on one view of a realistic scene.

    python bench/pbr_noise.py [--scene r1_fasteners] [--size 320x240] [--ref-spp 256] [--spp 4,8,16]

Prints a markdown table (sRGB errors on 0..1, the sensor model off so only the renderer's own
noise counts). Timings are wall-clock on this machine's cores: run it alone.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="r1_fasteners")
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--ref-spp", type=int, default=256)
    ap.add_argument("--spp", default="4,8,16")
    args = ap.parse_args()

    from fitngp.bench.realistic import scene_path
    from fitngp.sim.config import RenderConfig
    from fitngp.sim.pbr import PbrRenderer
    from fitngp.sim.scene import load_scene
    from fitngp.sim.truth import hemisphere_look_at_poses
    from fitngp.sim.world import sim_intrinsics

    w, h = (int(v) for v in args.size.lower().split("x"))
    scene = load_scene(scene_path(args.scene))
    K = sim_intrinsics(w, h)
    T = hemisphere_look_at_poses(scene.centre3, 0.3, 4, seed=0)[1]
    renderers = {d: PbrRenderer(scene, RenderConfig(engine="pbr", pbr_denoise=d)) for d in (False, True)}

    def srgb(x: np.ndarray) -> np.ndarray:
        return np.clip(x, 0.0, 1.0) ** (1 / 2.2)

    try:
        ref = srgb(renderers[False].render_linear(T, K, spp=args.ref_spp, seed=99))
        print(f"scene {args.scene}, {w}×{h}, reference {args.ref_spp} spp\n")
        print("| spp | denoised | s / view | median abs error | rms error |")
        print("| --- | --- | --- | --- | --- |")
        for spp in (int(s) for s in args.spp.split(",")):
            for d in (False, True):
                t = time.perf_counter()
                img = srgb(renderers[d].render_linear(T, K, spp=spp, seed=1))
                dt = time.perf_counter() - t
                e = np.abs(img - ref)
                rms = np.sqrt(np.mean(e ** 2))
                print(f"| {spp} | {'yes' if d else 'no'} | {dt:.2f} | {np.median(e):.4f} | {rms:.4f} |")
    finally:
        for r in renderers.values():
            r.close()


if __name__ == "__main__":
    main()
