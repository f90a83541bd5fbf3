"""The simulated wrist camera: renders the shared :class:`~fitngp.sim.world.SimWorld` from the TRUE
camera pose (true FK · true hand-eye), so the images carry the arm's and the calibration's errors
exactly as a real cell's do. Implements :class:`fitngp.drivers.base.Camera`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fitngp.camera import Intrinsics
from fitngp.drivers.base import CameraDisconnected, CameraTimeout, Frame

if TYPE_CHECKING:  # both import heavy modules (pbr: mitsuba); connect() picks one
    from fitngp.sim.pbr import PbrRenderer
    from fitngp.sim.render import Renderer, RenderOutput


class SimCamera:
    """A :class:`~fitngp.drivers.base.Camera` over a :class:`~fitngp.sim.world.SimWorld`.

    ``capture()`` renders (blocks ~0.1-0.5 s at 640×480) with sensor noise seeded by the view.
    Injected fault: ``world.sim.faults.camera_timeout_at_view = k`` makes the capture of scan view
    ``k`` (``world.view_index``; outside a scan the k-th ``capture()`` call, 0-based) raise
    :class:`CameraTimeout`, once.
    """

    def __init__(self, world: Any):
        self.world = world
        self._connected = False
        self._renderer: Renderer | PbrRenderer | None = None
        self._count = 0
        self._timeout_fired = False
        self.last_render: RenderOutput | None = None  # the RenderOutput of the last capture (depth, mask: ground truth)

    # lifecycle --------------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        """Builds the renderer for the world's scene (loading it by name from the sim config if the
        world has none yet). Raises InputError for an unknown scene."""
        from fitngp.sim.render import Renderer
        from fitngp.sim.scene import load_scene

        with self.world.lock:
            if self.world.scene is None:
                self.world.scene = load_scene(self.world.sim.scene)
            scene = self.world.scene
        if self.world.sim.render.engine == "pbr":
            from fitngp.sim.pbr import PbrRenderer

            self._renderer = PbrRenderer(scene, self.world.sim.render)
        else:
            self._renderer = Renderer(scene, self.world.sim.render)
        self._connected = True

    def close(self) -> None:
        """Safe to call twice."""
        self._connected = False
        self._renderer = None

    def __enter__(self) -> SimCamera:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # data ---------------------------------------------------------------------------------------
    def intrinsics(self) -> Intrinsics:
        """The TRUE intrinsics of the simulated camera (with the configured lens distortion)."""
        return self.world.intrinsics

    @property
    def captures(self) -> int:
        """How many times ``capture()`` was called."""
        return self._count

    def capture(self) -> Frame:
        """Renders the scene from the camera's true pose now. Raises CameraDisconnected when not
        connected, CameraTimeout when the configured fault fires."""
        if not self._connected or self._renderer is None:
            raise CameraDisconnected("simulated camera is not connected")
        view = self._count if self.world.view_index is None else int(self.world.view_index)
        self._count += 1
        k = self.world.sim.faults.camera_timeout_at_view
        if k >= 0 and view == k and not self._timeout_fired:
            self._timeout_fired = True
            raise CameraTimeout(f"simulated capture timed out at view {view} (injected fault)")
        with self.world.lock:
            base_T_cam = np.array(self.world.true_base_T_cam(capture=view), float)
            from fitngp.sim.world import pose_error

            err = pose_error(self.world.believed_base_T_cam(), base_T_cam)
            self.world.truth.frame_errors.append({"capture": view, **err})
            t = float(self.world.time)
            # capture noise: seeded by the sim seed and the view (a resumed scan renders it alike)
            rng = np.random.default_rng([self.world.sim.seed, 7919, view])
        if self._renderer is None:
            raise CameraDisconnected("the simulated camera is not connected")
        cached = self._cache_path(base_T_cam, view)
        if cached is not None and cached.is_file():
            rgb = np.load(cached)
            self.last_render = None
        else:
            out = self._renderer.render(base_T_cam, self.world.intrinsics, rng)
            self.last_render = out
            rgb = out.rgb
            if cached is not None:
                cached.parent.mkdir(parents=True, exist_ok=True)
                tmp = cached.with_suffix(".tmp.npy")
                np.save(tmp, rgb)
                tmp.replace(cached)   # never a half-written image for a reader beside it
        return Frame(rgb, t, float(self.world.camera.exposure_us),
                     {"base_T_cam_true": base_T_cam, "view": view})

    def _cache_path(self, base_T_cam: np.ndarray, view: int) -> Path | None:
        """Where ``sim.render_cache`` keeps this view's image: named by everything the image depends
        on (the scene, the sim config with its renderer and seed, the intrinsics, the true pose to
        1 nm and the view's noise seed), so a changed scene or pose never reads a stale image."""
        folder = self.world.sim.render_cache
        if not folder:
            return None
        import hashlib

        scene = self.world.scene
        h = hashlib.sha256()
        import dataclasses

        h.update(repr(dataclasses.replace(self.world.sim, realtime=False, render_cache="")).encode())
        src = Path(str(self.world.sim.scene))
        h.update(src.read_bytes() if src.suffix in (".yaml", ".yml") and src.is_file() else repr(scene).encode())
        h.update(repr(self.world.intrinsics).encode())
        h.update(np.round(np.asarray(base_T_cam, float), 9).tobytes())
        h.update(str(view).encode())
        return Path(folder).expanduser() / f"view_{view:04d}_{h.hexdigest()[:20]}.npy"
