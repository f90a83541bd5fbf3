"""The ray-cast renderer of the simulated cell: RGB as a real wrist camera sees it, plus truth.

Per view (OpenCV camera axes, ``base_T_cam``; any :class:`~fitngp.drivers.base.Intrinsics`):

- **rays** through each (distorted) pixel, inverted exactly from OpenCV's distortion model
  (k1 k2 p1 p2 k3) by Newton's method, so ``cv2.projectPoints`` of a pixel's ray lands on the
  pixel and ``cv2.undistortPoints`` of the pixel returns the ray, to ~1e-9 px;
- **the planes** (the table with its graph paper, printed patches such as a ChArUco board) are
  intersected analytically in numpy for every pixel, and their textures are filtered over the
  pixel's footprint (:mod:`fitngp.sim.textures`): anti-aliased at one ray per pixel;
- **the objects** go through Embree (embreex directly: ~4.5 M rays/s on one core, against
  ~0.3 M/s through trimesh's wrapper), only for the pixels inside their projected bounding boxes,
  supersampled there (``RenderConfig.supersample``² rays per pixel) so their edges are smooth;
- **shading**: Lambertian for every surface, plus for metal parts Blinn–Phong highlights and a
  reflected environment (bright ceiling, dark floor), so parts glint and change with the view
  as real zinc-plated steel does; soft shadows from spherical lights with shadow rays only
  where a shadow can fall (an object's own pixels, and the table inside each object's shadow
  box, also supersampled);
- **sensor**: exposure, sRGB gamma, Gaussian noise on [0, 1] intensities, 8-bit output.

Truth from the pixel-centre ray: z-depth along the optical axis (m, inf where nothing), the
instance mask (0 = table / nothing, i + 1 = ``scene.objects[i]``) and geometric normals
(base frame).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from fitngp.camera import Intrinsics
from fitngp.sim.config import RenderConfig
from fitngp.sim.scene import Scene
from fitngp.sim.textures import MipTexture, paper_albedo

EXPOSURE = 0.33          # linear radiance → sensor value: the paper under the key light is ~0.8
AMBIENT = 0.25           # sky term (hemisphere light)
TABLE_EXTENT = 1.5       # m: the table ends this far from the scene centre
WALL_RGB = np.array([0.18, 0.18, 0.2])
METAL_SHININESS = 60.0
MATTE_SHININESS = 20.0
SHADOW_EPS = 2e-5        # m: shadow rays start this far off the surface
_MIN_CHUNK = 20000       # rays: below this a thread's share costs more to hand over than to compute
_GAMMA_LUT = (np.linspace(0.0, 1.0, 16384) ** (1 / 2.2) * 255.0).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# the camera model


def _dist5(dist: tuple[float, ...]) -> np.ndarray:
    d = np.zeros(5)
    d[: len(dist)] = dist[:5]
    return d


def distort_normalized(x: np.ndarray, y: np.ndarray, dist: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's distortion of normalized image coordinates (k1 k2 p1 p2 k3)."""
    k1, k2, p1, p2, k3 = _dist5(dist)
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
            y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)


def undistort_normalized(xd: np.ndarray, yd: np.ndarray, dist: tuple[float, ...],
                         iterations: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """The exact inverse of :func:`distort_normalized` (Newton's method; converges to ~1e-15 within
    the lens's monotonic range)."""
    d = _dist5(dist)
    if not np.any(d):
        return xd.copy(), yd.copy()
    k1, k2, p1, p2, k3 = d
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dr = k1 + r2 * (2 * k2 + 3 * k3 * r2)
        fx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
        fy = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
        a = radial + 2 * x * x * dr + 2 * p1 * y + 6 * p2 * x
        b = 2 * x * y * dr + 2 * p1 * x + 2 * p2 * y
        c = b
        e = radial + 2 * y * y * dr + 6 * p1 * y + 2 * p2 * x
        det = a * e - b * c
        x = x - (e * fx - b * fy) / det
        y = y - (a * fy - c * fx) / det
    return x, y


def project_points(points_cam: np.ndarray, K: Intrinsics) -> np.ndarray:
    """(N, 3) camera-frame points → (N, 2) distorted pixel coordinates (as ``cv2.projectPoints``)."""
    p = np.asarray(points_cam, float)
    x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    xd, yd = distort_normalized(x, y, K.dist)
    return np.c_[K.fx * xd + K.cx, K.fy * yd + K.cy]


def pixel_rays(u: np.ndarray, v: np.ndarray, K: Intrinsics) -> np.ndarray:
    """Camera-frame ray directions ``(x, y, 1)`` (N, 3) through pixel coordinates ``u, v`` (pixel
    centres at integers): the ray parameter is the z-depth."""
    x, y = undistort_normalized((np.asarray(u, float) - K.cx) / K.fx, (np.asarray(v, float) - K.cy) / K.fy, K.dist)
    return np.stack([x, y, np.ones_like(x)], axis=-1)


# ---------------------------------------------------------------------------------------------


@dataclass
class RenderOutput:
    """One rendered view. ``rgb`` (H, W, 3) uint8; ``depth`` (H, W) float32 z-depth m (inf where
    nothing); ``mask`` (H, W) uint16 instance id (0 table/nothing, i+1 objects[i]); ``normals``
    (H, W, 3) float32 base frame; ``linear`` (H, W, 3) float32 noise-free sensor values 0..1."""

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    normals: np.ndarray
    linear: np.ndarray


def _rotate(v: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``v @ R.T`` for (N, 3) ``v``: cv2.transform is ~100x faster than numpy's matmul for this shape."""
    import cv2

    v = np.ascontiguousarray(v, np.float64)
    return cv2.transform(v.reshape(-1, 1, 3), np.ascontiguousarray(R, np.float64)).reshape(-1, 3)


def _dot(v: np.ndarray, n: np.ndarray) -> np.ndarray:
    return v[:, 0] * n[0] + v[:, 1] * n[1] + v[:, 2] * n[2]


def _srgb_to_linear(img: np.ndarray) -> np.ndarray:
    return (np.asarray(img, np.float32) / 255.0) ** 2.2


class _Patch:
    def __init__(self, patch, origin: np.ndarray):
        T = np.asarray(patch.base_T_patch, float)
        self.R = T[:3, :3]
        self.p0 = T[:3, 3] - origin
        self.n = self.R[:, 2]
        self.size = tuple(float(s) for s in patch.size_m)
        img = np.asarray(patch.image)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            from fitngp.errors import InputError

            raise InputError(f"patch {patch.name!r}: image must be (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
        h, w = img.shape[:2]
        self.tex = MipTexture(_srgb_to_linear(img), (0.0, 0.0), (self.size[0] / w, self.size[1] / h))


class Renderer:
    """Renders one :class:`Scene` from any camera; build once per scene, call :meth:`render` per view.

    Builds the Embree scene (objects in the base frame, shifted to the scene centre so float32
    keeps ~10 nm precision) and caches the pixel rays per intrinsics.
    """

    def __init__(self, scene: Scene, cfg: RenderConfig | None = None):
        import embreex.rtcore_scene as rtcs
        from embreex.mesh_construction import TriangleMesh
        from trimesh.graph import smooth_shade

        self.scene = scene
        self.cfg = cfg or RenderConfig()
        self.origin = scene.centre3.astype(float)
        self.embree = rtcs.EmbreeScene()
        self.vnormals: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.fnormals: list[np.ndarray] = []
        self.corners: list[np.ndarray] = []
        for obj in scene.objects:
            T = np.asarray(obj.base_T_obj, float)
            sm = smooth_shade(obj.mesh, angle=np.radians(15))  # hex flats stay sharp, circles smooth
            if len(sm.faces) != len(obj.mesh.faces):  # pragma: no cover - trimesh keeps face order
                sm = obj.mesh
            v = sm.vertices @ T[:3, :3].T + T[:3, 3] - self.origin
            TriangleMesh(self.embree, v.astype(np.float32), sm.faces.astype(np.int32))
            self.vnormals.append(sm.vertex_normals @ T[:3, :3].T)
            self.faces.append(np.asarray(sm.faces))
            self.fnormals.append(sm.face_normals @ T[:3, :3].T)  # primID indexes sm.faces
            lo, hi = obj.mesh.bounds
            c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            self.corners.append(c @ T[:3, :3].T + T[:3, 3] - self.origin)
        self.patches = [_Patch(p, self.origin) for p in scene.patches]
        self.lights = [(np.asarray(li.position, float) - self.origin, li) for li in scene.lights]
        self.table_h = 0.0  # table z relative to the origin
        self.shadow_boxes = self._shadow_boxes()
        self._ray_cache: dict = {}
        self._threads = self.cfg.threads or os.cpu_count() or 1
        self._executor: Any = None  # a ThreadPoolExecutor, made on the first large call
        self.materials = np.array([o.material in ("metal", "steel", "aluminium") for o in scene.objects], bool)
        self.colours = np.array([o.colour for o in scene.objects], float).reshape(-1, 3)

    # ---------------------------------------------------------------------------------------
    def _shadow_boxes(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Where on the table a shadow may fall: per object and shadow-casting light, the convex
        hull of the object's footprint and its bounding box's shadow, padded by the penumbra, as
        (AABB [xmin, ymin, xmax, ymax], edge normals (E, 2), offsets (E,)) (origin-relative)."""
        from scipy.spatial import ConvexHull

        boxes = []
        for L, li in self.lights:
            if not li.shadows:
                continue
            for c in self.corners:
                h = np.clip(L[2] - c[:, 2], 1e-6, None)
                s = (L[2] - self.table_h) / h
                q = L[None, :2] + (c[:, :2] - L[None, :2]) * s[:, None]
                pts = np.vstack([q, c[:, :2]])
                pad = li.radius * float(np.max(c[:, 2] - self.table_h)) / max(L[2] - np.max(c[:, 2]), 1e-3) + 2e-3
                hull = pts[ConvexHull(pts).vertices]  # counter-clockwise
                e = np.roll(hull, -1, axis=0) - hull
                nrm = np.c_[e[:, 1], -e[:, 0]]
                nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)  # outward
                off = np.einsum("ij,ij->i", nrm, hull) + pad
                aabb = np.r_[pts.min(axis=0) - pad, pts.max(axis=0) + pad]
                boxes.append((aabb, nrm, off))
        return boxes

    def _in_shadow_region(self, P: np.ndarray) -> np.ndarray:
        """(N,) bool: table points (origin-relative) where some object's shadow may fall."""
        out = np.zeros(len(P), bool)
        for aabb, nrm, off in self.shadow_boxes:
            cand = np.nonzero((P[:, 0] >= aabb[0]) & (P[:, 0] <= aabb[2]) & (P[:, 1] >= aabb[1])
                              & (P[:, 1] <= aabb[3]))[0]
            if len(cand):
                inside = np.all(P[cand, :2] @ nrm.T <= off[None, :], axis=1)
                out[cand[inside]] = True
        return out

    def _rays(self, K: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel-centre rays (H·W, 3) and their derivatives along u and v (camera frame)."""
        if K not in self._ray_cache:
            v, u = np.mgrid[0:K.height, 0:K.width].astype(float)
            d = pixel_rays(u.ravel(), v.ravel(), K).reshape(K.height, K.width, 3)
            # np.asarray: numpy's stubs type np.gradient as an array or a tuple of them
            du = np.asarray(np.gradient(d, axis=1)) if K.width > 1 else np.zeros_like(d)
            dv = np.asarray(np.gradient(d, axis=0)) if K.height > 1 else np.zeros_like(d)
            if len(self._ray_cache) > 4:
                self._ray_cache.clear()
            self._ray_cache[K] = (d.reshape(-1, 3), du.reshape(-1, 3), dv.reshape(-1, 3))
        return self._ray_cache[K]

    def _object_pixels(self, cam_T_o: np.ndarray, K: Intrinsics) -> np.ndarray:
        """(H, W) bool: pixels inside any object's projected bounding box (padded 2 px)."""
        H, W = K.height, K.width
        mask = np.zeros((H, W), bool)
        t = np.linspace(0, 1, 9)
        edges = [(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1]
        for c in self.corners:
            pts = np.concatenate([c[i] + (c[j] - c[i]) * t[:, None] for i, j in edges])
            pc = pts @ cam_T_o[:3, :3].T + cam_T_o[:3, 3]
            if np.any(pc[:, 2] < 1e-3):
                if np.any(pc[:, 2] > 0):
                    mask[:] = True
                continue
            uv = project_points(pc, K)
            u0, v0 = np.floor(uv.min(axis=0) - 2).astype(int)
            u1, v1 = np.ceil(uv.max(axis=0) + 2).astype(int)
            u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, W - 1), min(v1, H - 1)
            if u0 <= u1 and v0 <= v1:
                mask[v0:v1 + 1, u0:u1 + 1] = True
        return mask

    # ---------------------------------------------------------------------------------------
    def _planes(self, o: np.ndarray, d: np.ndarray, du: np.ndarray, dv: np.ndarray, scale: float):
        """Analytic hits of the table and patches: t (N,), which (N,) (-1 none, 0 table, k+1
        patch k), albedo (N, 3), normal (N, 3) facing the camera.

        Every ray's result depends on that ray alone, so the rays are split over
        ``RenderConfig.threads`` threads (numpy and OpenCV release the GIL in their loops): the
        same image; a whole 640×480 view 0.418 → 0.362 s on two cores."""
        n = len(d)
        k = self._threads if n >= 2 * _MIN_CHUNK else 1
        if k <= 1:
            return self._planes_rays(o, d, du, dv, scale)
        cuts = np.linspace(0, n, min(k, n // _MIN_CHUNK) + 1).astype(int)
        parts = list(self._pool().map(lambda ab: self._planes_rays(o, d[ab[0]:ab[1]], du[ab[0]:ab[1]],
                                                                     dv[ab[0]:ab[1]], scale),
                                      zip(cuts[:-1], cuts[1:])))
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(4))

    def _pool(self):
        if self._executor is None:
            from concurrent.futures import ThreadPoolExecutor

            self._executor = ThreadPoolExecutor(self._threads, thread_name_prefix="fitngp-render")
        return self._executor

    def _planes_rays(self, o: np.ndarray, d: np.ndarray, du: np.ndarray, dv: np.ndarray, scale: float):
        n = len(d)
        t = np.full(n, np.inf)
        which = np.full(n, -1, np.int64)
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = (self.table_h - o[2]) / d[:, 2]
        px, py = o[0] + tt * d[:, 0], o[1] + tt * d[:, 1]
        ok = (tt > 0) & (np.abs(px) < TABLE_EXTENT) & (np.abs(py) < TABLE_EXTENT)
        t[ok] = tt[ok]
        which[ok] = 0
        local = []
        for k, p in enumerate(self.patches):
            nd = _dot(d, p.n)
            with np.errstate(divide="ignore", invalid="ignore"):
                tp = ((p.p0 - o) @ p.n) / nd
            Pl = _rotate(o + tp[:, None] * d - p.p0, p.R.T)
            inside = (tp > 0) & (tp < t) & (Pl[:, 0] >= 0) & (Pl[:, 0] <= p.size[0]) & \
                     (Pl[:, 1] >= 0) & (Pl[:, 1] <= p.size[1])
            t[inside] = tp[inside]
            which[inside] = k + 1
            local.append((Pl, nd))
        albedo = np.zeros((n, 3))
        normal = np.zeros((n, 3))
        table = which == 0
        sel: slice | np.ndarray
        if table.all():
            sel = slice(None)
            tz, ds, dus, dvs, x, y = t, d, du, dv, px, py
        else:
            sel = np.nonzero(table)[0]
            tz, ds, dus, dvs, x, y = t[sel], d[sel], du[sel], dv[sel], px[sel], py[sel]
        if len(tz):
            # footprint of the (sub)pixel on the table: dP = t (d' − (n·d')/(n·d) d), n = z
            rz = 1.0 / ds[:, 2]
            ts = tz * scale
            ru, rv = dus[:, 2] * rz, dvs[:, 2] * rz
            wx = np.hypot(ts * (dus[:, 0] - ru * ds[:, 0]), ts * (dvs[:, 0] - rv * ds[:, 0]))
            wy = np.hypot(ts * (dus[:, 1] - ru * ds[:, 1]), ts * (dvs[:, 1] - rv * ds[:, 1]))
            albedo[sel] = paper_albedo(x + self.origin[0], y + self.origin[1], wx, wy, self.scene.paper)
            normal[sel, 2] = 1.0
        for k, p in enumerate(self.patches):
            sel = np.nonzero(which == k + 1)[0]
            if not len(sel):
                continue
            Pl, nd = local[k]
            ds, dus, dvs, tz = d[sel], du[sel], dv[sel], t[sel]
            ndk = nd[sel]
            Pu = tz[:, None] * (dus - (_dot(dus, p.n) / ndk)[:, None] * ds) * scale
            Pv = tz[:, None] * (dvs - (_dot(dvs, p.n) / ndk)[:, None] * ds) * scale
            fp = np.maximum(np.linalg.norm(Pu, axis=1), np.linalg.norm(Pv, axis=1))
            albedo[sel] = p.tex.sample(Pl[sel, 0], Pl[sel, 1], fp)
            normal[sel] = -np.sign(ndk)[:, None] * p.n
        return t, which, albedo, normal

    def _visibility(self, P: np.ndarray, n_geo: np.ndarray, sub_index: np.ndarray) -> list[np.ndarray]:
        """Per light, (N,) 1 where the light's sample point is visible from P (soft shadows: each
        subsample sees a different point of the spherical light, on a fixed spiral)."""
        out = []
        S2 = self.cfg.supersample ** 2
        k = sub_index.astype(float)
        r = np.sqrt((k + 0.5) / S2)
        a = k * 2.399963
        for L, li in self.lights:
            vis = np.ones(len(P), np.float32)
            if li.shadows and len(P) and self.scene.objects:
                Ls = L + li.radius * np.c_[r * np.cos(a), r * np.sin(a), np.zeros_like(r)]
                o = P + n_geo * SHADOW_EPS
                dirs = Ls - o
                # a face turned away from the light point shadows itself: no ray needed (halves the
                # rays on large objects)
                facing = np.einsum("ij,ij->i", dirs, n_geo) > 0
                vis[~facing] = 0.0
                f = np.nonzero(facing)[0]
                if len(f):
                    occ = self.embree.run(o[f].astype(np.float32), dirs[f].astype(np.float32), query="OCCLUDED")
                    vis[f[occ != -1]] = 0.0
            out.append(vis)
        return out

    def _shade_table(self, P: np.ndarray, albedo: np.ndarray, vis: list[np.ndarray]) -> np.ndarray:
        """Linear radiance (N, 3) of table points (normal +z, Lambertian)."""
        irr = np.full(len(P), AMBIENT)
        for (L, li), v in zip(self.lights, vis):
            dx, dy, dz = L[0] - P[:, 0], L[1] - P[:, 1], L[2] - P[:, 2]
            irr += li.intensity * np.clip(dz, 0, None) / np.sqrt(dx * dx + dy * dy + dz * dz) * v
        return albedo * (irr * EXPOSURE)[:, None]

    def _shade(self, P, n_s, view, albedo, metal, vis, spec_strength):
        """Linear radiance (N, 3). ``view``: unit vectors from the point to the camera."""
        col = albedo * (AMBIENT * (0.6 + 0.4 * np.clip(n_s[:, 2], -1, 1)))[:, None]
        spec = np.zeros(len(P))
        for (L, li), v in zip(self.lights, vis):
            ld = L - P
            ld /= np.linalg.norm(ld, axis=1, keepdims=True)
            ndl = np.clip(np.einsum("ij,ij->i", n_s, ld), 0, None)
            col += albedo * (li.intensity * ndl * v)[:, None]
            if metal is not None and np.any(metal):
                h = ld + view
                h /= np.linalg.norm(h, axis=1, keepdims=True)
                ndh = np.clip(np.einsum("ij,ij->i", n_s, h), 0, None)
                spec += li.intensity * v * (ndl > 0) * ndh ** METAL_SHININESS * 2.0
        if metal is not None and np.any(metal):
            # metal: weak diffuse, strong highlight and a reflected environment (ceiling bright)
            r = 2 * np.einsum("ij,ij->i", n_s, view)[:, None] * n_s - view
            env = 0.2 + 1.9 * np.clip(0.5 + 0.5 * r[:, 2], 0, 1) ** 4  # ceiling bright, floor dark
            m = metal.astype(float)[:, None]
            metal_col = 0.35 * col + spec_strength * albedo * (spec + env)[:, None]
            col = col * (1 - m) + metal_col * m
        return col * EXPOSURE

    # ---------------------------------------------------------------------------------------
    def render(self, base_T_cam: np.ndarray, K: Intrinsics, rng: np.random.Generator | None = None) -> RenderOutput:
        """Render from ``base_T_cam`` (4×4, OpenCV axes, metres). Noise is added when ``rng`` is
        given (``RenderConfig.noise_std``). Blocks; ~0.3 s of CPU at 640×480 for a handful of parts."""
        base_T_cam = np.asarray(base_T_cam, float)
        if base_T_cam.shape != (4, 4):
            raise ValueError(f"base_T_cam must be 4×4, got {base_T_cam.shape}")
        H, W = K.height, K.width
        S = self.cfg.supersample
        R = base_T_cam[:3, :3]
        o = base_T_cam[:3, 3] - self.origin
        cam_T_o = np.eye(4)
        cam_T_o[:3, :3] = R.T
        cam_T_o[:3, 3] = -R.T @ o
        dc, dcu, dcv = self._rays(K)
        d, du, dv = _rotate(dc, R), _rotate(dcu, R), _rotate(dcv, R)

        # 1) the planes at one ray per pixel, their textures filtered analytically
        t, which, alb, nrm = self._planes(o, d, du, dv, 1.0)
        hit = which >= 0
        depth = np.where(hit, t, np.inf)
        mask = np.zeros(H * W, np.uint16)
        normals = nrm  # zero where nothing was hit

        # 2) objects: pixel-centre rays inside their projected boxes give the truth, the colour of
        #    object interiors, and show which pixels to supersample: silhouettes, creases (hex
        #    edges, the hole's rim) and their neighbours
        ss = np.zeros(0, np.int64)
        centre_hits = None
        if self.scene.objects:
            op = np.nonzero(self._object_pixels(cam_T_o, K).ravel())[0]
            if len(op):
                res = self.embree.run(np.broadcast_to(o, (len(op), 3)).astype(np.float32),
                                      d[op].astype(np.float32), output=1)
                g = res["geomID"]
                tf = res["tfar"].astype(float)
                closer = (g >= 0) & (tf < depth[op])
                px = op[closer]
                depth[px] = tf[closer]
                mask[px] = g[closer] + 1
                normals[px] = self._geo_normals(g[closer], res["primID"][closer])
                centre_hits = (px, g[closer], res["primID"][closer], res["u"][closer], res["v"][closer])
            ss = self._detail_pixels(mask.reshape(H, W), normals.reshape(H, W, 3), S)

        # 3) the planes' shading; soft shadows where an object's shadow may fall (the pixel's
        #    centre point against S×S points of the light: the penumbra is wider than a pixel)
        plane_px = hit & (mask == 0)
        if len(ss):
            plane_px[ss] = False
        hs = np.nonzero(plane_px)[0]
        P = o + t[hs, None] * d[hs]
        vis = [np.ones(len(hs), np.float32) for _ in self.lights]
        if self.cfg.shadows and len(self.shadow_boxes) and len(hs):
            nz = np.nonzero(self._in_shadow_region(P))[0]
            if len(nz):
                S2 = S * S
                Pn = np.repeat(P[nz], S2, axis=0)
                vv = self._visibility(Pn, np.repeat(nrm[hs[nz]], S2, axis=0), np.tile(np.arange(S2), len(nz)))
                for v_all, v_n in zip(vis, vv):
                    v_all[nz] = v_n.reshape(len(nz), S2).mean(axis=1)
        img = np.empty((H * W, 3))
        img[:] = WALL_RGB
        on_table = which[hs] == 0
        if on_table.all():
            img[hs] = self._shade_table(P, alb[hs], vis)
        else:
            img[hs] = self._shade(P, nrm[hs], None, alb[hs], None, vis, 0.0)
        if centre_hits is not None:
            px, g, prim, bu, bv = centre_hits
            interior = np.ones(len(px), bool)
            if len(ss):
                interior[np.isin(px, ss)] = False
            if interior.any():
                sel = px[interior]
                img[sel] = self._shade_objects(o, d[sel], depth[sel], g[interior], prim[interior], bu[interior],
                                               bv[interior], None)
        if len(ss):
            img[ss] = self._supersample(ss, o, R, K, S)

        lin = np.clip(img, 0, None).reshape(H, W, 3).astype(np.float32)
        # gamma through a 14-bit table (pow on every channel costs ~20 ms at 640×480)
        out = _GAMMA_LUT[(np.minimum(lin, 1.0) * (len(_GAMMA_LUT) - 1) + 0.5).astype(np.int32)]
        if rng is not None and self.cfg.noise_std > 0:
            out = out + rng.standard_normal(out.shape, dtype=np.float32) * np.float32(self.cfg.noise_std * 255.0)
        rgb = np.clip(np.rint(out), 0, 255).astype(np.uint8)
        return RenderOutput(rgb, depth.reshape(H, W).astype(np.float32), mask.reshape(H, W),
                            normals.reshape(H, W, 3).astype(np.float32), lin)

    def _geo_normals(self, g: np.ndarray, prim: np.ndarray) -> np.ndarray:
        out = np.zeros((len(g), 3))
        for k in np.unique(g):
            s = g == k
            out[s] = self.fnormals[k][prim[s]]
        return out

    def _supersample(self, px: np.ndarray, o: np.ndarray, R: np.ndarray, K: Intrinsics, S: int) -> np.ndarray:
        """Mean linear colour (len(px), 3) of S×S subsamples in each of the pixels ``px``."""
        W = K.width
        offs = (np.arange(S) + 0.5) / S - 0.5
        gy, gx = np.meshgrid(offs, offs, indexing="ij")
        ox, oy = gx.ravel(), gy.ravel()
        S2 = S * S
        u = (px % W)[:, None] + ox[None, :]
        v = (px // W)[:, None] + oy[None, :]
        dc = pixel_rays(u.ravel(), v.ravel(), K)
        _, dcu, dcv = self._rays(K)
        d = _rotate(dc, R)
        du = np.repeat(_rotate(dcu[px], R), S2, axis=0)
        dv = np.repeat(_rotate(dcv[px], R), S2, axis=0)
        sub = np.tile(np.arange(S2), len(px))
        n = len(d)
        t, which, alb, nrm = self._planes(o, d, du, dv, 1.0 / S)
        col = np.empty((n, 3))
        col[:] = WALL_RGB
        if self.scene.objects:
            res = self.embree.run(np.broadcast_to(o, (n, 3)).astype(np.float32), d.astype(np.float32), output=1)
            g = res["geomID"]
            tf = res["tfar"].astype(float)
            oh = np.nonzero((g >= 0) & (tf < t))[0]
            if len(oh):
                go, pr = g[oh], res["primID"][oh]
                col[oh] = self._shade_objects(o, d[oh], tf[oh], go, pr, res["u"][oh], res["v"][oh], sub[oh])
                which[oh] = 1000 + go
        planes = np.nonzero((which >= 0) & (which < 1000))[0]
        if len(planes):
            P = o + t[planes, None] * d[planes]
            vis = [np.ones(len(planes), np.float32) for _ in self.lights]
            if self.cfg.shadows and self.scene.objects and len(self.shadow_boxes):
                nz = np.nonzero(self._in_shadow_region(P))[0]
                if len(nz):
                    vv = self._visibility(P[nz], nrm[planes][nz], sub[planes][nz])
                    for v_all, v_need in zip(vis, vv):
                        v_all[nz] = v_need
            if np.all(which[planes] == 0):
                col[planes] = self._shade_table(P, alb[planes], vis)
            else:
                col[planes] = self._shade(P, nrm[planes], None, alb[planes], None, vis, 0.0)
        return col.reshape(len(px), S2, 3).mean(axis=1)

    def _detail_pixels(self, mask: np.ndarray, normals: np.ndarray, S: int) -> np.ndarray:
        """Flat indices of the pixels to supersample: every pixel next to a change of instance
        (silhouettes) or of surface normal by more than 20° (creases), dilated by one pixel."""
        import cv2

        if S <= 1:
            return np.zeros(0, np.int64)
        edge = np.zeros(mask.shape, bool)
        cos_crease = np.cos(np.radians(20.0))
        for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
            a = mask[max(dy, 0):, max(dx, 0):mask.shape[1] + min(dx, 0)]
            b = mask[:mask.shape[0] - dy, max(-dx, 0):mask.shape[1] - max(dx, 0)]
            na = normals[max(dy, 0):, max(dx, 0):mask.shape[1] + min(dx, 0)]
            nb = normals[:mask.shape[0] - dy, max(-dx, 0):mask.shape[1] - max(dx, 0)]
            diff = (a != b) | (((a > 0) | (b > 0)) & (np.einsum("ijk,ijk->ij", na, nb) < cos_crease))
            edge[max(dy, 0):, max(dx, 0):mask.shape[1] + min(dx, 0)] |= diff
            edge[:mask.shape[0] - dy, max(-dx, 0):mask.shape[1] - max(dx, 0)] |= diff
        if not edge.any():
            return np.zeros(0, np.int64)
        near = cv2.dilate(edge.astype(np.uint8), np.ones((3, 3), np.uint8))
        return np.flatnonzero(near)

    def _shade_objects(self, o: np.ndarray, d: np.ndarray, tf: np.ndarray, g: np.ndarray, prim: np.ndarray,
                       bu: np.ndarray, bv: np.ndarray, sub: np.ndarray | None) -> np.ndarray:
        """Linear colour (N, 3) of object hits along rays ``d`` at ``tf``. ``sub``: the subsample
        index of each ray (picks its point on the light), or None for one ray per pixel, whose
        shadow is then the mean over S×S light points."""
        bu, bv = bu.astype(float), bv.astype(float)
        ns = np.zeros((len(g), 3))
        for k in np.unique(g):
            s = g == k
            f = self.faces[k][prim[s]]
            vn = self.vnormals[k]
            ns[s] = ((1 - bu[s] - bv[s])[:, None] * vn[f[:, 0]] + bu[s, None] * vn[f[:, 1]]
                     + bv[s, None] * vn[f[:, 2]])
        ns /= np.linalg.norm(ns, axis=1, keepdims=True) + 1e-12
        ng = self._geo_normals(g, prim)
        back = np.einsum("ij,ij->i", ng, d) > 0  # seen from inside (never for closed meshes)
        ng[back] *= -1
        ns[back] *= -1
        P = o + tf[:, None] * d
        view = -d / np.linalg.norm(d, axis=1, keepdims=True)
        if not self.cfg.shadows:
            vis = [np.ones(len(g), np.float32) for _ in self.lights]
        elif sub is not None:
            vis = self._visibility(P, ng, sub)
        else:
            S2 = self.cfg.supersample ** 2
            vv = self._visibility(np.repeat(P, S2, axis=0), np.repeat(ng, S2, axis=0),
                                  np.tile(np.arange(S2), len(g)))
            vis = [v.reshape(len(g), S2).mean(axis=1) for v in vv]
        metal = self.materials[g]
        return self._shade(P, ns, view, self.colours[g], metal, vis, self.cfg.specular)
