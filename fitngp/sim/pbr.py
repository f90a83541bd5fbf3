"""A physically based render path for the simulated cell (Mitsuba 3 path tracer), beside the fast
ray caster of :mod:`fitngp.sim.render` (which stays for the tests).

What it renders, per view (``base_T_cam``, OpenCV axes; any :class:`Intrinsics`):

- **light transport**: Mitsuba's ``path`` integrator (global illumination: inter-reflections
  between the parts, the mat and the bench), ``max_depth`` bounces, ``spp`` samples per pixel;
- **materials**: rough conductors for metal (GGX; zinc-plated steel ``Cr``-like grey, bright
  aluminium ``Al`` with a low roughness), rough plastic for printed / moulded parts (dark plastic
  at 3-6 % albedo), diffuse for cardboard and the mat's print;
- **lights**: the scene's lights as spherical area emitters (their radius sets the penumbra),
  a ceiling panel, and an environment map of a room (bright ceiling and a window, grey walls,
  dark floor) that metal parts reflect;
- **the world beyond the table** (:class:`fitngp.sim.scene.World`): a finite printed mat on a
  bench top that ends, the floor below, the robot's base, a wall and a fixture;
- **the sensor**, per image: exposure (auto-exposure hunting, log-normal), white balance (per
  channel gains), shot + read noise on linear values, sRGB gamma, 8-bit quantisation;
- **the lens**: optional OpenCV distortion k1 k2 p1 p2 (k3): the pinhole image is rendered over
  a wider field and resampled through the exact inverse of the model, so ``cv2.projectPoints``
  of a point lands where the point is drawn.

Truth (depth, instance mask, normals) comes from the ray caster's exact Embree pass on the same
geometry (objects and distractors; a distractor's pixels are 0 in the mask, like the table).

Mitsuba is an optional extra (``pip install -e ".[pbr]"``): this module imports it only when a
:class:`PbrRenderer` is built. The ``scalar_rgb`` variant runs on any CPU (the LLVM variants need
a working LLVM JIT; on this machine ``llvm_ad_rgb`` failed to compile its kernels).
"""

from __future__ import annotations

import functools
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fitngp.camera import Intrinsics
from fitngp.errors import InputError
from fitngp.sim.config import RenderConfig
from fitngp.sim.render import Renderer, RenderOutput, undistort_normalized
from fitngp.sim.scene import Scene

#: OpenCV camera axes (x right, y down, z forward) → Mitsuba's (x left, y up, z forward)
CV_TO_MI = np.diag([-1.0, -1.0, 1.0, 1.0])
MAT_TEXELS = 2048
_GAMMA_LUT = (np.linspace(0.0, 1.0, 16384) ** (1 / 2.2) * 255.0).astype(np.float32)

#: material presets: name → Mitsuba BSDF dict builder (colour is a linear RGB albedo / tint)
METALS = {"metal": ("Cr", 0.16), "steel": ("Cr", 0.16), "aluminium": ("Al", 0.07), "brass": ("Cu", 0.12)}


def available() -> bool:
    """True when Mitsuba 3 imports (the ``pbr`` extra is installed)."""
    try:
        import mitsuba  # noqa: F401
    except ImportError:
        return False
    return True


def _mitsuba(threads: int | None = None):
    try:
        import mitsuba as mi
    except ImportError:
        raise InputError("the physically based renderer needs Mitsuba 3: pip install -e \".[pbr]\" "
                         "(or set sim.render.engine: raycast)") from None
    if mi.variant() is None:
        mi.set_variant("scalar_rgb")
    if threads:
        import drjit as dr

        dr.set_thread_count(int(threads))
    return mi


def _bsdf(material: str, colour: tuple[float, float, float], roughness: float | None = None) -> dict:
    rgb = [float(c) for c in colour]
    if material in METALS:
        preset, alpha = METALS[material]
        return {"type": "roughconductor", "material": preset, "distribution": "ggx",
                "alpha": float(roughness if roughness is not None else alpha),
                "specular_reflectance": {"type": "rgb", "value": [min(1.0, c / 0.65) for c in rgb]}}
    if material in ("plastic", "dark_plastic"):
        return {"type": "roughplastic", "distribution": "ggx", "alpha": float(roughness or 0.25),
                "diffuse_reflectance": {"type": "rgb", "value": rgb}}
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": rgb}}


def _matrix(T: np.ndarray):
    import mitsuba as mi

    return mi.ScalarTransform4f(np.asarray(T, float).tolist())


def _rect(centre: tuple[float, float, float], size: tuple[float, float], R: np.ndarray | None = None) -> np.ndarray:
    """to_world of Mitsuba's rectangle ([-1, 1]² in z = 0, normal +z) with the given size and centre."""
    T = np.eye(4)
    T[:3, :3] = (np.eye(3) if R is None else R) @ np.diag([size[0] / 2, size[1] / 2, 1.0])
    T[:3, 3] = centre
    return T


def _patch_to_world(patch) -> np.ndarray:
    """to_world of Mitsuba's rectangle for a printed patch (:class:`~fitngp.sim.scene.TexturedPatch`).

    Local x is the patch's x and local y its −y, so the rectangle's normal is the patch's −z, out
    of the print (Mitsuba's diffuse surface is one-sided). The bitmap then needs its rows in the
    other order (:func:`_print_albedo`): a ChArUco board rendered otherwise is mirrored and not
    detected (tests/test_sim_pbr.py). The print is lifted 0.1 mm out of it (a plate's top face), so it
    never shares a plane with the mat it lies on.
    """
    B = np.asarray(patch.base_T_patch, float)
    w, h = patch.size_m
    x, y, z = B[:3, 0], B[:3, 1], B[:3, 2]
    T = np.eye(4)
    T[:3, 0] = x * w / 2
    T[:3, 1] = -y * h / 2
    T[:3, 2] = -z
    T[:3, 3] = B[:3, 3] + x * w / 2 + y * h / 2 - z * 1e-4
    return T


def _print_albedo(image: np.ndarray) -> np.ndarray:
    """A printed sRGB image as a linear albedo (ink at ~4%, white paper at ~85%), its rows in the
    order :func:`_patch_to_world`'s rectangle reads them."""
    lin = (np.asarray(image, np.float32)[::-1] / 255.0) ** 2.2
    return np.ascontiguousarray(0.04 + 0.81 * lin, dtype=np.float32)


@functools.lru_cache(maxsize=4)
def _mat_image(paper_key: tuple, texels: int, filter_m: float = 0.0) -> np.ndarray:
    """The printed mat as a linear image (texels × texels × 3), box-filtered over ``filter_m`` (at
    least a texel). A path tracer samples the texture at random points in a pixel: a 0.1 mm line
    every millimetre seen at ~0.5 mm a pixel is then most of the image noise (2.7 % median at 16 spp,
    measured); pre-filtered over about a pixel's footprint (as a lens would blur it) it is not."""
    from fitngp.sim.scene import Paper
    from fitngp.sim.textures import paper_albedo

    paper = Paper(*paper_key)
    sx, sy = paper.size
    x0, y0 = paper.centre[0] - sx / 2, paper.centre[1] - sy / 2
    j, i = np.meshgrid((np.arange(texels) + 0.5) / texels, (np.arange(texels) + 0.5) / texels)
    # image row 0 is the mat's +y edge (Mitsuba's uv: v up)
    x = x0 + j.ravel() * sx
    y = y0 + (1.0 - i.ravel()) * sy
    alb = paper_albedo(x, y, np.full(x.shape, max(sx / texels, filter_m)), np.full(x.shape, max(sy / texels, filter_m)),
                       paper)
    return alb.reshape(texels, texels, 3).astype(np.float32)


def _wood_image(n: int = 512, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    y = np.linspace(0, 1, n)[:, None]
    x = np.linspace(0, 1, n)[None, :]
    grain = 0.5 + 0.5 * np.sin(2 * np.pi * (14 * y + 0.6 * np.sin(2 * np.pi * 3 * x) + rng.uniform()))
    noise = rng.normal(0, 1, (n // 8, n // 8))
    import cv2

    noise = np.asarray(cv2.resize(noise, (n, n), interpolation=cv2.INTER_CUBIC), float)
    v = 0.75 + 0.12 * grain + 0.05 * noise
    base = np.array([0.36, 0.25, 0.15])
    return np.clip(v[..., None] * base, 0, 1).astype(np.float32)


def _room_envmap(h: int = 128) -> np.ndarray:
    """An equirectangular room (Mitsuba's envmap frame: +y up): bright ceiling, a window, walls, floor."""
    w = 2 * h
    theta = (np.arange(h) + 0.5) / h * np.pi          # 0 at the zenith
    phi = (np.arange(w) + 0.5) / w * 2 * np.pi
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    up = np.cos(th)
    img = np.empty((h, w, 3), np.float32)
    img[:] = np.where(up[..., None] > 0, 0.35 + 0.55 * up[..., None] ** 2, 0.08 + 0.04 * (1 + up[..., None]))
    img *= np.array([1.0, 0.98, 0.94])
    win = (np.abs(ph - 1.2) < 0.35) & (up > 0.05) & (up < 0.45)
    img[win] = np.array([2.2, 2.3, 2.6])
    lamp = (np.abs(ph - 4.0) < 0.12) & (up > 0.85)
    img[lamp] = 4.0
    return img


def mitsuba_scene_dict(scene: Scene, tmp: Path, cfg: RenderConfig) -> dict:
    """The Mitsuba scene dictionary of ``scene`` (meshes written as PLY under ``tmp``), without a sensor."""
    import trimesh

    mi = _mitsuba()
    d: dict[str, Any] = {"type": "scene",
                         "integrator": {"type": "path", "max_depth": int(cfg.pbr_max_depth)}}
    for k, obj in enumerate([*scene.objects, *scene.distractors]):
        m = obj.world_mesh()
        p = tmp / f"obj_{k}.ply"
        p.write_bytes(trimesh.exchange.ply.export_ply(m, encoding="binary", include_attributes=False))
        d[f"obj_{k}"] = {"type": "ply", "filename": str(p), "face_normals": _faceted(obj),
                         "bsdf": _bsdf(obj.material, obj.colour)}
    w = scene.world
    tz = scene.table_z
    paper = scene.paper
    mat = _mat_image((tuple(paper.centre), tuple(paper.size), paper.seed), MAT_TEXELS, cfg.pbr_mat_filter_mm / 1000)
    d["mat"] = {"type": "rectangle", "to_world": _matrix(_rect((paper.centre[0], paper.centre[1], tz), paper.size)),
                "bsdf": {"type": "diffuse", "reflectance": {"type": "bitmap", "bitmap": mi.Bitmap(mat),
                                                            "raw": True, "filter_type": "bilinear"}}}
    for k, patch in enumerate(scene.patches):
        d[f"patch_{k}"] = {"type": "rectangle", "to_world": _matrix(_patch_to_world(patch)),
                           "bsdf": {"type": "diffuse", "reflectance": {"type": "bitmap",
                                                                       "bitmap": mi.Bitmap(_print_albedo(patch.image)),
                                                                       "raw": True, "filter_type": "bilinear"}}}
    if w is not None:
        bx0, by0, bx1, by1 = w.bench
        bz = tz - w.mat_thickness
        d["bench"] = {"type": "rectangle",
                      "to_world": _matrix(_rect(((bx0 + bx1) / 2, (by0 + by1) / 2, bz), (bx1 - bx0, by1 - by0))),
                      "bsdf": {"type": "diffuse", "reflectance": {"type": "bitmap", "bitmap": mi.Bitmap(_wood_image()),
                                                                  "raw": True}}}
        # the bench's front edge, the floor
        d["floor"] = {"type": "rectangle", "to_world": _matrix(_rect(((bx0 + bx1) / 2, 0.0, bz - w.bench_height),
                                                                     (6.0, 6.0))),
                      "bsdf": _bsdf("matte", (0.18, 0.18, 0.19))}
        Rx = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]])  # normal +z → −y
        d["bench_front"] = {"type": "rectangle",
                            "to_world": _matrix(_rect(((bx0 + bx1) / 2, by0, bz - w.bench_height / 2),
                                                      (bx1 - bx0, w.bench_height), Rx)),
                            "bsdf": _bsdf("matte", (0.25, 0.18, 0.11))}
        if w.wall_x is not None:
            Ry = np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0.0]])  # normal +z → −x (facing the robot)
            d["wall"] = {"type": "rectangle", "to_world": _matrix(_rect((w.wall_x, 0.0, bz + 0.6), (1.2, 4.0), Ry)),
                         "bsdf": _bsdf("matte", w.wall_colour)}
        if w.robot_base:
            d["robot_base"] = {"type": "cylinder", "p0": [0.0, 0.0, bz], "p1": [0.0, 0.0, bz + 0.09],
                               "radius": 0.075, "bsdf": _bsdf("plastic", (0.55, 0.57, 0.6), 0.3)}
            d["robot_cap"] = {"type": "disk", "to_world": _matrix(_rect((0.0, 0.0, bz + 0.09), (0.15, 0.15))),
                              "bsdf": _bsdf("plastic", (0.08, 0.22, 0.45), 0.3)}
            d["robot_shoulder"] = {"type": "cylinder", "p0": [0.0, 0.0, bz + 0.09], "p1": [0.0, 0.0, bz + 0.16],
                                   "radius": 0.06, "bsdf": _bsdf("aluminium", (0.6, 0.6, 0.62), 0.3)}
        for k, (centre, size, colour) in enumerate(w.fixtures):
            cube = np.eye(4)
            cube[:3, :3] = np.diag(np.asarray(size, float) / 2)
            cube[:3, 3] = [centre[0], centre[1], bz + size[2] / 2]
            d[f"fixture_{k}"] = {"type": "cube", "to_world": _matrix(cube), "bsdf": _bsdf("matte", colour)}
    for k, li in enumerate(scene.lights):
        # a light's intensity is the ray caster's irradiance on a facing surface at its distance
        dist = float(np.linalg.norm(np.asarray(li.position) - scene.centre3))
        r = max(float(li.radius), 0.01)
        radiance = li.intensity * dist ** 2 / (np.pi * r ** 2) * cfg.pbr_light_gain
        # emitter sampling in proportion to what each light gives the scene (uniform picking left
        # the key light to a third of the shadow rays: 18 % noise on the mat at 16 spp)
        d[f"light_{k}"] = {"type": "sphere", "center": list(map(float, li.position)), "radius": r,
                           "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [radiance] * 3},
                                       "sampling_weight": float(li.intensity)}}
    d["env"] = {"type": "envmap", "bitmap": mi.Bitmap(_room_envmap()), "scale": float(cfg.pbr_env_gain),
                "sampling_weight": 0.3 * float(cfg.pbr_env_gain),
                # Mitsuba's envmap is +y up; the base frame is +z up
                "to_world": _matrix(np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1.0]]) @
                                    np.diag([1, 1, 1, 1.0]))}
    return d


def _faceted(obj: Any) -> bool:
    # hex flats and boxes stay sharp; Mitsuba interpolates vertex normals when a PLY has them, and
    # trimesh's export writes none, so faces are flat either way
    return True


@dataclass
class _View:
    width: int
    height: int
    fx: float
    cx: float
    cy: float
    remap: tuple[np.ndarray, np.ndarray] | None


def _render_geometry(K: Intrinsics) -> _View:
    """The pinhole image to render for ``K``: ``K`` itself without distortion; with distortion a
    wider pinhole image (same focal length) and the remap from ``K``'s pixels into it."""
    if not np.any(np.asarray(K.dist, float)):
        return _View(K.width, K.height, K.fx, K.cx, K.cy, None)
    v, u = np.mgrid[0:K.height, 0:K.width].astype(np.float64)
    x, y = undistort_normalized((u.ravel() - K.cx) / K.fx, (v.ravel() - K.cy) / K.fy, K.dist)
    pu, pv = K.fx * x, K.fy * y
    pad = 2
    u0, u1 = int(np.floor(pu.min())) - pad, int(np.ceil(pu.max())) + pad
    v0, v1 = int(np.floor(pv.min())) - pad, int(np.ceil(pv.max())) + pad
    W, H = u1 - u0 + 1, v1 - v0 + 1
    mx = (pu - u0).reshape(K.height, K.width).astype(np.float32)
    my = (pv - v0).reshape(K.height, K.width).astype(np.float32)
    return _View(W, H, K.fx, float(-u0), float(-v0), (mx, my))


class PbrRenderer:
    """The physically based counterpart of :class:`fitngp.sim.render.Renderer`: same ``render``
    signature and output (``rgb``, truth ``depth``/``mask``/``normals``, ``linear``)."""

    def __init__(self, scene: Scene, cfg: RenderConfig | None = None):
        self.scene = scene
        self.cfg = cfg or RenderConfig(engine="pbr")
        self.mi = _mitsuba(self.cfg.pbr_threads or os.cpu_count())
        self._tmp = tempfile.TemporaryDirectory(prefix="fitngp_pbr_")
        self.scene_dict = mitsuba_scene_dict(scene, Path(self._tmp.name), self.cfg)
        self._mi_scene = self.mi.load_dict(self.scene_dict)
        self._aov: Any = None  # the path tracer with albedo and normal beside it (pbr_denoise), built on first use
        # truth from the exact ray caster over the objects and the distractors
        truth_scene = Scene(scene.name, [*scene.objects, *scene.distractors], scene.table_z, scene.centre,
                            list(scene.lights), scene.paper)
        self._truth = Renderer(truth_scene, RenderConfig(supersample=1, shadows=False, noise_std=0.0))
        self._n_objects = len(scene.objects)

    def silhouette_coverage(self, base_T_cam: np.ndarray, K: Intrinsics, spp: int = 64) -> np.ndarray:
        """(H, W) float32: the fraction of each pixel the objects cover, path traced (black objects
        against a uniform white environment, nothing else): the renderer's camera convention,
        free of shading, for checking against the ray caster."""
        if getattr(self, "_sil_scene", None) is None:
            d = {k: v for k, v in self.scene_dict.items() if k.startswith("obj_") or k in ("type",)}
            for k in list(d):
                if k.startswith("obj_"):
                    d[k] = {**d[k], "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0] * 3}}}
            d["integrator"] = {"type": "direct"}
            d["env"] = {"type": "constant", "radiance": {"type": "rgb", "value": [1.0] * 3}}
            self._sil_scene = self.mi.load_dict(d)
        view = _render_geometry(K)
        img = np.asarray(self.mi.render(self._sil_scene, sensor=self._sensor(base_T_cam, view, spp, 0)),
                         np.float32)[..., 0]
        if view.remap is not None:
            import cv2

            img = np.asarray(cv2.remap(img, view.remap[0], view.remap[1], cv2.INTER_LINEAR,
                                       borderMode=cv2.BORDER_REPLICATE), np.float32)
        return np.clip(1.0 - img, 0.0, 1.0)

    def close(self) -> None:
        self._tmp.cleanup()

    def _sensor(self, base_T_cam: np.ndarray, view: _View, spp: int, seed: int):
        fov = float(np.degrees(2 * np.arctan(view.width / 2 / view.fx)))
        # principal point: OpenCV pixel centres are integers, Mitsuba's film samples at +0.5
        off_x = (view.cx - (view.width - 1) / 2) / view.width
        off_y = (view.cy - (view.height - 1) / 2) / view.height
        return self.mi.load_dict({
            "type": "perspective", "fov": fov, "fov_axis": "x", "near_clip": 0.005, "far_clip": 20.0,
            "principal_point_offset_x": -off_x, "principal_point_offset_y": -off_y,
            "to_world": _matrix(np.asarray(base_T_cam, float) @ CV_TO_MI),
            "sampler": {"type": "independent", "sample_count": int(spp), "seed": int(seed)},
            "film": {"type": "hdrfilm", "width": int(view.width), "height": int(view.height),
                     "pixel_format": "rgb", "rfilter": {"type": "box"}}})

    def render_linear(self, base_T_cam: np.ndarray, K: Intrinsics, spp: int | None = None,
                      seed: int = 0) -> np.ndarray:
        """The noise-free (Monte Carlo noise aside) linear image (H, W, 3) float32 at ``K``."""
        view = _render_geometry(K)
        sensor = self._sensor(base_T_cam, view, spp or self.cfg.pbr_spp, seed)
        if self.cfg.pbr_denoise:
            # the same path tracing, with the first hit's albedo and shading normal beside it: the
            # denoiser keeps the mat's print and the parts' edges where those say they are
            if self._aov is None:
                path = {"type": "path", "max_depth": int(self.cfg.pbr_max_depth)}
                self._aov = self.mi.load_dict({"type": "aov", "aovs": "albedo:albedo,nn:sh_normal", "integrator": path})
            buf = np.asarray(self.mi.render(self._mi_scene, sensor=sensor, integrator=self._aov, seed=int(seed)),
                             np.float32)
            img = denoise(buf[..., :3], buf[..., 3:6], buf[..., 6:9])
        else:
            img = np.asarray(self.mi.render(self._mi_scene, sensor=sensor, seed=int(seed)), np.float32)[..., :3]
        if view.remap is not None:
            import cv2

            img = np.asarray(cv2.remap(img, view.remap[0], view.remap[1], cv2.INTER_LINEAR,
                                       borderMode=cv2.BORDER_REPLICATE), np.float32)
        return img * np.float32(self.cfg.pbr_exposure)

    def render(self, base_T_cam: np.ndarray, K: Intrinsics, rng: np.random.Generator | None = None) -> RenderOutput:
        base_T_cam = np.asarray(base_T_cam, float)
        if base_T_cam.shape != (4, 4):
            raise ValueError(f"base_T_cam must be 4×4, got {base_T_cam.shape}")
        seed = int(rng.integers(0, 2**31 - 1)) if rng is not None else 0
        lin = self.render_linear(base_T_cam, K, seed=seed)
        truth = self._truth.render(base_T_cam, K, None)
        mask = truth.mask.copy()
        mask[mask > self._n_objects] = 0  # distractors are not objects
        out = lin
        if rng is not None:
            out = sensor_model(lin, rng, self.cfg)
        rgb = _GAMMA_LUT[(np.clip(out, 0.0, 1.0) * (len(_GAMMA_LUT) - 1) + 0.5).astype(np.int32)]
        if rng is not None:
            rgb = rgb + rng.uniform(-0.5, 0.5, rgb.shape).astype(np.float32)  # dither before quantising
        return RenderOutput(np.clip(np.rint(rgb), 0, 255).astype(np.uint8), truth.depth, mask, truth.normals, lin)


def denoise(img: np.ndarray, albedo: np.ndarray | None = None, normal: np.ndarray | None = None) -> np.ndarray:
    """The path tracer's Monte Carlo noise removed from a linear (HDR) image (H, W, 3) float32,
    guided by the first hit's ``albedo`` and ``normal`` when given (so texture and edges stay).

    A camera has no Monte Carlo noise: at the sample counts a suite can afford (6-16 a pixel) the
    speckle is 3-18 % of the signal, several times a real sensor's shot and read noise, and it
    starves both the field and any feature matcher. Intel Open Image Denoise (``pyoidn``, the
    denoiser production renderers ship) removes it; :func:`sensor_model` then adds the camera's
    own noise."""
    try:
        import pyoidn
    except ImportError as exc:  # pragma: no cover - pyoidn is in the pbr and dev extras
        raise InputError("sim.render.pbr_denoise needs Intel Open Image Denoise: pip install -e \".[pbr]\" "
                         "(or set sim.render.pbr_denoise: false)") from exc
    def arr(x, lo, hi):
        return None if x is None else np.ascontiguousarray(np.clip(x, lo, hi), np.float32)

    out = pyoidn.denoise(arr(img, 0.0, None), arr(albedo, 0.0, 1.0), arr(normal, -1.0, 1.0), hdr=True)
    return np.asarray(out, np.float32)


def sensor_model(lin: np.ndarray, rng: np.random.Generator, cfg: RenderConfig) -> np.ndarray:
    """A camera's per-image variation and noise on linear values: exposure (log-normal, ``pbr_exposure_ev``
    std in stops), white balance (per-channel gains, ``pbr_wb`` std), shot noise (variance
    ``pbr_shot`` · signal) and read noise (``pbr_read`` std), all on [0, 1]."""
    ev = rng.normal(0.0, cfg.pbr_exposure_ev)
    wb = 1.0 + rng.normal(0.0, cfg.pbr_wb, 3)
    x = lin * np.float32(2.0 ** ev) * wb.astype(np.float32)
    var = cfg.pbr_shot * np.clip(x, 0, None) + cfg.pbr_read ** 2
    return x + rng.standard_normal(x.shape, dtype=np.float32) * np.sqrt(var).astype(np.float32)
