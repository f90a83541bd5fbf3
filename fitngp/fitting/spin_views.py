"""The spin of a fitted part about its symmetry axis, read from the captured views.

Some features that carry a part's spin are too fine for the field: a socket screw's 6 mm hex
socket has corners 0.46 mm outside its inscribed circle, one pixel at 0.3 m on a 640×480
camera (0.55 mm/px) and one local-field voxel. On the default scene's trained field the socket
was a blob (no hex in any cross-section even after 60 s of local training), the field-based spin
refinement (:mod:`fitngp.fitting.spin`) found an edge at 30% of its points and left the spin
10.9° off. The images still show the socket (a lit far wall inside a dark end face, 8–10 px
across), and the model says exactly what shape to look for.

:func:`refine_spin_views` scores a spin by how well the model's *facet partition* explains the
pixels around its spin-sensitive surface, in every view that sees that surface:

- the model at the spin is ray cast (``spin_views_supersample``² rays per pixel) into a crop
  around the projected spin-sensitive points; each ray is labelled by the facet group it hits
  (faces grouped by normal within 12°: one label per socket wall, per hex face, per band of a
  cylinder), by "another fitted object" where one of them is in front, or by "background";
- each pixel's colour is modelled as the area-weighted mean colour of the labels in it, one
  unknown colour per label and view (least squares): this is the region-based idea of
  PWP3D-style trackers, without any lighting model: a socket wall may be lit or dark, it only
  has to be one colour;
- the residual, divided by the crop's variance, averaged over the views, is the score. The fit's
  translation error (0.3–0.9 mm) moves the projection by 1–2 px, which would otherwise swamp a
  spin's 0.3 px, so the score is taken with the part moved by one 3-D translation that all the
  views share: each view's label image is shifted by that translation's projection, continuously
  (a shifted pixel's label areas, counted from its supersamples, are bilinear in the shift:
  exact for the ray-cast labels), the translation solved by Nelder–Mead and held fixed while the
  spins are compared, so the score varies smoothly with the spin (a shift per view, searched
  afresh at each spin, made it ripple by ~1% at a degree's scale: two minima 6° apart near a
  socket screw's true spin, and the search's start picked one);
- the spin is the minimum of the score: a 5° grid over one symmetry period (the whole ±30° of a
  hex part) at the translation solved at the fitted spin, the translation solved again at the
  grid's best, every 1° step within a grid step of it, then a parabola.

The spin is observable where at least ``spin_views_min`` views see a fifth of the sensitive
surface and the score varies over the period by ``spin_views_min_contrast`` of its minimum
(25% for the default scene's socket screw, 40% for a hex bolt); elsewhere the pose is left alone.
Measured on the default scene: the socket screw 10.9° → 1°; docs/fit.md has the 43 instances of
the four M8 scenes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import cast

import numpy as np
import trimesh

from fitngp.fitting.config import FitConfig
from fitngp.fitting.field.data import pixel_dirs
from fitngp.fitting.models import ObjectModel
from fitngp.fitting.spin import spin_points
from fitngp.fitting.symmetry import _rot_z


@dataclass
class PosedViews:
    """Captured images with their (refined) camera poses, for the image-based steps of the fit.

    ``poses``: (N, 4, 4) ``base_T_cam`` (OpenCV axes, m); ``intrinsics``: one
    :class:`~fitngp.drivers.base.Intrinsics` per view; ``load(i)``: view i's (H, W, 3) uint8 RGB
    (read on first use, then kept as float32).
    """

    poses: np.ndarray
    intrinsics: list
    load: Callable[[int], np.ndarray]
    _cache: dict = field(default_factory=dict, repr=False)

    @classmethod
    def from_dataset(cls, dataset, poses: np.ndarray | None = None) -> PosedViews:
        """The dataset's views at ``poses`` (a field's refined poses; the dataset's own if None)."""
        P = dataset.poses() if poses is None else np.asarray(poses, float)
        if len(P) != len(dataset):
            P = dataset.poses()
        return cls(P, [f.intrinsics for f in dataset.frames], dataset.image)

    def __len__(self) -> int:
        return len(self.poses)

    def image(self, i: int) -> np.ndarray:
        if i not in self._cache:
            self._cache[i] = np.asarray(self.load(i), np.float32)
        return self._cache[i]


def _face_labels(model: ObjectModel, cos_tol: float = float(np.cos(np.radians(12.0)))) -> np.ndarray:
    """Each face's facet group: faces whose normals agree within 12° share a label (greedy)."""
    key = ("spin_view_labels", cos_tol)
    if key not in model.meta:
        fn = np.asarray(model.mesh.face_normals, float)
        reps: list[np.ndarray] = []
        labels = np.empty(len(fn), np.int64)
        for i, n in enumerate(fn):
            for k, r in enumerate(reps):
                if n @ r > cos_tol:
                    labels[i] = k
                    break
            else:
                reps.append(n)
                labels[i] = len(reps) - 1
        model.meta[key] = labels
    return model.meta[key]


def _project(K, pc: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points → (N, 2) pixels, with the camera's distortion."""
    import cv2

    uv, _ = cv2.projectPoints(pc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K.K, np.asarray(K.dist, np.float64))
    return uv[:, 0]


_VISIBILITY_POINTS = 800
"""At most this many of the surface points decide a view's visibility and crop."""


@dataclass
class _View:
    index: int
    box: tuple[int, int, int, int]   # u0, v0, u1, v1 (pixels, exclusive ends)
    origins_m: np.ndarray            # supersampled rays of the padded crop, base frame
    dirs_m: np.ndarray
    other_t: np.ndarray              # distance to another fitted object along each ray (inf: none)
    J: np.ndarray                    # (2, 3): the part's image motion [du, dv] (px) per metre it moves
    rgb: np.ndarray                  # (H*W, 3) crop colours, float32 (the residual's products)
    yy: float                        # sum of squared deviations of the crop
    rr: float                        # sum of squares of the crop


class _Scorer:
    """Scores spins of one model near one pose over the views that see its spin-sensitive surface."""

    def __init__(self, views: PosedViews | None, model: ObjectModel, T: np.ndarray, cfg: FitConfig,
                 others: list[tuple[trimesh.Trimesh, np.ndarray]], points: tuple | None = None,
                 crop_world: np.ndarray | None = None, same_views_as: _Scorer | None = None):
        """``points``: (P, N) model-frame surface that the views must see and the crops hold (the
        spin-sensitive surface by default); ``crop_world``: more base-frame points each crop must
        hold; ``same_views_as``: score on another scorer's views and crops (another model there)."""
        self.model, self.T, self.cfg = model, np.asarray(T, float), cfg
        self.S = int(cfg.spin_views_supersample)
        self.ramp, self.ramp_ridge = bool(cfg.spin_views_ramp), float(cfg.spin_views_ramp_ridge)
        self.pad = int(np.ceil(cfg.spin_views_shift_px))
        self.labels = _face_labels(model)
        self.n_labels = int(self.labels.max()) + 3           # facets, other object, background
        self.views: list[_View]
        if same_views_as is not None:
            self.views = same_views_as.views
        elif views is None:
            raise ValueError("a _Scorer needs the posed views or another scorer's (same_views_as)")
        else:
            P, N = spin_points(model, cfg) if points is None else points
            self.views = self._select(views, P, N, others, crop_world)
        self.delta: np.ndarray | None = None       # the shared translation (m), solved on first use
        self._labels: dict[tuple[int, bytes], np.ndarray] = {}

    def _select(self, views: PosedViews, P: np.ndarray, N: np.ndarray, others,
                crop_world: np.ndarray | None = None) -> list[_View]:
        cfg, T, S, pad = self.cfg, self.T, self.S, self.pad
        mesh = self.model.mesh
        if len(P) > _VISIBILITY_POINTS:
            # which views see the surface, and where its crop lies, from an even subset of its
            # points: the fractions to ±3%, the crops' edges to a fraction of a pixel (ray casts
            # of every point of every view were a third of the step's time)
            keep = np.linspace(0, len(P) - 1, _VISIBILITY_POINTS).round().astype(np.int64)
            P, N = P[keep], N[keep]
        Pw = P @ T[:3, :3].T + T[:3, 3]
        Nw = N @ T[:3, :3].T
        # concatenating meshes gives a mesh (trimesh types it as the Geometry base)
        moved = [m.copy().apply_transform(To) for m, To in others]
        other_mesh = cast(trimesh.Trimesh, trimesh.util.concatenate(moved)) if others else None
        cands = []
        for i in range(len(views)):
            cam = views.poses[i][:3, 3]
            to_cam = cam - Pw
            dist = np.linalg.norm(to_cam, axis=1)
            to_cam /= dist[:, None]
            front = np.einsum("ij,ij->i", to_cam, Nw) > 0.1
            if front.sum() < cfg.spin_views_min_visible * len(P):
                continue
            idx = np.nonzero(front)[0]
            o_m = (Pw[idx] + 1e-5 * to_cam[idx] - T[:3, 3]) @ T[:3, :3]
            blocked = mesh.ray.intersects_any(o_m, to_cam[idx] @ T[:3, :3])
            if other_mesh is not None:
                blocked |= other_mesh.ray.intersects_any(Pw[idx] + 1e-5 * to_cam[idx], to_cam[idx])
            vis = idx[~blocked]
            if len(vis) < cfg.spin_views_min_visible * len(P):
                continue
            cands.append((len(vis), i, vis))
        cands.sort(key=lambda c: -c[0])
        out = []
        for _, i, vis in cands[: cfg.spin_views_max]:
            K = views.intrinsics[i]
            base_T_cam = views.poses[i]
            cam_T_base = np.linalg.inv(base_T_cam)
            inside = Pw[vis] if crop_world is None else np.concatenate([Pw[vis], crop_world])
            pc = inside @ cam_T_base[:3, :3].T + cam_T_base[:3, 3]
            if np.any(pc[:, 2] <= 1e-3):
                continue
            uv = _project(K, pc)
            u0, v0 = np.floor(uv.min(0)).astype(int) - 3
            u1, v1 = np.ceil(uv.max(0)).astype(int) + 4
            if u0 - pad < 0 or v0 - pad < 0 or u1 + pad > K.width or v1 + pad > K.height:
                continue   # the feature leaves the image: its crop would be cut
            img = views.image(i)
            if img.ndim != 3 or img.shape[:2] != (K.height, K.width):
                continue   # an image that does not match its intrinsics: not this step's to judge
            rgb = img[v0:v1, u0:u1, :3].reshape(-1, 3).astype(np.float64)
            yy = float(((rgb - rgb.mean(0)) ** 2).sum())
            if yy <= 1e-6:
                continue
            uu = (u0 - pad) + (np.arange((u1 - u0 + 2 * pad) * S) + 0.5) / S - 0.5
            vv = (v0 - pad) + (np.arange((v1 - v0 + 2 * pad) * S) + 0.5) / S - 0.5
            U, V = np.meshgrid(uu, vv)
            d = pixel_dirs(K, U, V) @ base_T_cam[:3, :3].T
            o = np.broadcast_to(base_T_cam[:3, 3], d.shape).copy()
            other_t = np.full(len(d), np.inf)
            if other_mesh is not None:
                locs, ray_idx, _ = other_mesh.ray.intersects_location(o, d, multiple_hits=False)
                if len(ray_idx):
                    other_t[ray_idx] = np.linalg.norm(locs - o[ray_idx], axis=1)
            p0 = np.stack([T[:3, 3]] + [T[:3, 3] + 1e-4 * e for e in np.eye(3)])
            uv0 = _project(K, p0 @ cam_T_base[:3, :3].T + cam_T_base[:3, 3])
            J = ((uv0[1:] - uv0[0]) / 1e-4).T
            out.append(_View(i, (u0, v0, u1, v1), o, d, other_t, J, rgb.astype(np.float32), yy,
                             float((rgb ** 2).sum())))
        return out

    def _label_image(self, view: _View, T: np.ndarray) -> np.ndarray:
        key = (view.index, T.tobytes())
        if key in self._labels:   # the search scores some spins twice (the coarse optimum, once per view set)
            return self._labels[key]
        mesh = self.model.mesh
        om = (view.origins_m - T[:3, 3]) @ T[:3, :3]
        dm = view.dirs_m @ T[:3, :3]
        # the first face each ray hits (embree's fast path: no hit points); the distance only where
        # another fitted object lies on the ray, from the hit face's plane
        tri = np.asarray(mesh.ray.intersects_first(om, dm), np.int64)
        hit = tri >= 0
        lab = np.full(len(om), self.n_labels - 1, np.int64)            # background
        lab[hit] = self.labels[tri[hit]]
        other = np.isfinite(view.other_t)
        lab[other & ~hit] = self.n_labels - 2                           # another object, the model missed
        k = np.nonzero(other & hit)[0]
        if len(k):
            n = np.asarray(mesh.face_normals)[tri[k]]
            d = dm[k] / np.linalg.norm(dm[k], axis=1, keepdims=True)
            den = np.einsum("ij,ij->i", d, n)
            t = np.einsum("ij,ij->i", np.asarray(mesh.triangles)[tri[k], 0] - om[k], n) / np.where(
                np.abs(den) > 1e-12, den, 1e-12)
            lab[k[view.other_t[k] < t]] = self.n_labels - 2            # another object in front
        u0, v0, u1, v1 = view.box
        out = lab.reshape((v1 - v0 + 2 * self.pad) * self.S, (u1 - u0 + 2 * self.pad) * self.S)
        self._labels[key] = out
        return out

    def _present(self, lab: np.ndarray) -> tuple[np.ndarray, int]:
        """The label image renumbered to the labels present in it (found by counting: the labels
        are small integers), and how many there are."""
        present = np.flatnonzero(np.bincount(lab.ravel(), minlength=self.n_labels))
        remap = np.zeros(self.n_labels, np.int64)
        remap[present] = np.arange(len(present))
        return remap[lab], len(present)

    def _where(self, view: _View, delta: np.ndarray) -> tuple[int, int, float, float]:
        """The supersample cell (y0, x0) and fractions (fy, fx) at which the crop's first pixel
        reads its label image with the labels moved by the projection of ``delta`` (m), clipped
        to ±``spin_views_shift_px``: the crop's pixel j reads the supersamples from
        S·(pad − shift) + j·S (the image has 2·pad·S supersamples more than the crop each way)."""
        S, pad = self.S, self.pad
        du, dv = np.clip(view.J @ delta, -pad, pad)
        y, x = S * (pad - dv), S * (pad - du)
        y0, x0 = int(min(np.floor(y), 2 * pad * S - 1)), int(min(np.floor(x), 2 * pad * S - 1))
        return y0, x0, y - y0, x - x0

    def _corners(self, view: _View, labels: tuple[np.ndarray, int], y0: int, x0: int) -> np.ndarray:
        """(H·W, 4·L) float32: the label areas of the crop's pixels read from the supersample cells
        (y0, x0), (y0, x0 + 1), (y0 + 1, x0) and (y0 + 1, x0 + 1), side by side (the bilinear
        weights combine them). Each pixel's areas are counted from its S×S supersamples."""
        inv, L = labels
        S = self.S
        u0, v0, u1, v1 = view.box
        H, W = v1 - v0, u1 - u0
        pix = np.repeat(np.arange(H * W) * L, S * S)
        out = []
        for a, b in ((y0, x0), (y0, x0 + 1), (y0 + 1, x0), (y0 + 1, x0 + 1)):
            sub = inv[a: a + H * S, b: b + W * S].reshape(H, S, W, S).transpose(0, 2, 1, 3).reshape(-1)
            out.append(np.bincount(pix + sub, minlength=H * W * L).reshape(H * W, L))
        X = (np.stack(out, axis=1) / (S * S)).astype(np.float32)          # (H·W, 4, L)
        if self.ramp:
            # each label's colour a plane over the crop: 1, x, y (the crop's pixel coordinates in ±1)
            yy, xx = np.meshgrid(np.linspace(-1.0, 1.0, H), np.linspace(-1.0, 1.0, W), indexing="ij")
            B = np.stack([np.ones(H * W), xx.ravel(), yy.ravel()], axis=1).astype(np.float32)
            X = (X[..., None] * B[:, None, None, :]).reshape(H * W, 4, 3 * L)
        return X.reshape(H * W, -1)

    @staticmethod
    def _weights(fy: float, fx: float) -> np.ndarray:
        return np.array([(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx])

    def _residual(self, view: _View, labels: tuple[np.ndarray, int], delta: np.ndarray,
                  cache: dict | None = None) -> float:
        """The normalised residual of the piecewise-constant colour model in ``view`` (``labels``:
        its label image renumbered, and the label count, from :meth:`_present`), the labels moved
        by the projection of ``delta`` (m). ``cache``: the normal equations of the four corner
        reads per supersample cell, kept for the translation's solve (which evaluates a few cells
        a hundred times)."""
        y0, x0, fy, fx = self._where(view, delta)
        w = self._weights(fy, fx)
        L = labels[1] * (3 if self.ramp else 1)
        if cache is None:
            A = (self._corners(view, labels, y0, x0).reshape(-1, 4, L) * w[None, :, None].astype(np.float32)).sum(1)
            AtA = (A.T @ A).astype(np.float64)
            b = (A.T @ view.rgb).astype(np.float64)
        else:
            if (y0, x0) not in cache:
                X = self._corners(view, labels, y0, x0)
                cache[(y0, x0)] = ((X.T @ X).astype(np.float64).reshape(4, L, 4, L),
                                   (X.T @ view.rgb).astype(np.float64).reshape(4, L, 3))
            G, g = cache[(y0, x0)]
            AtA = np.einsum("k,kamb,m->ab", w, G, w)
            b = np.einsum("k,kac->ac", w, g)
        ridge = 1e-9 * np.eye(L)
        if self.ramp:   # a slope costs: a small label's plane would fit anything
            d = np.repeat(np.diag(AtA)[0::3], 3)
            ridge += np.diag(np.where(np.arange(L) % 3 == 0, 0.0, self.ramp_ridge * d))
        mu = np.linalg.solve(AtA + ridge, b)
        return (view.rr - float(np.einsum("lc,lc->", b, mu))) / view.yy

    def score(self, theta: float, views: int | None = None) -> float:
        """Mean score at a spin ``theta`` (rad) over the first ``views`` views (those that see the
        most; all by default), at the shared translation ``self.delta``; where that is None, it is
        solved here first (Nelder–Mead from zero, to 10 µm) and kept."""
        from scipy.optimize import minimize

        T = self.T.copy()
        T[:3, :3] = T[:3, :3] @ _rot_z(theta)
        used = self.views[:views]
        labels = [self._present(self._label_image(v, T)) for v in used]
        if self.delta is None:
            caches: list[dict] = [{} for _ in used]

            def mean_residual(delta_mm: np.ndarray) -> float:
                d = np.asarray(delta_mm, float) * 1e-3
                return float(np.mean([self._residual(v, lab, d, c) for v, lab, c in zip(used, labels, caches)]))

            simplex = np.vstack([np.zeros(3), 0.3 * np.eye(3)])     # mm: about half a pixel
            r = minimize(mean_residual, np.zeros(3), method="Nelder-Mead",
                         options={"xatol": 0.01, "fatol": 1e-6, "initial_simplex": simplex})
            self.delta = np.asarray(r.x, float) * 1e-3
        return float(np.mean([self._residual(v, lab, self.delta) for v, lab in zip(used, labels)]))


def refine_spin_views(views: PosedViews, model: ObjectModel, base_T_obj: np.ndarray, cfg: FitConfig,
                      others: list[tuple[trimesh.Trimesh, np.ndarray]] | None = None,
                      window_deg: float | None = None) -> tuple[np.ndarray, float | None, dict]:
    """(the pose with its spin read from the views, the turn in degrees or None, details).

    ``others``: (mesh in metres, ``base_T_obj``) of the other fitted objects, which may hide the
    part in some views. The turn is None (pose unchanged) where the spin is not observable in the
    views (module doc); details: ``views`` used, ``contrast`` of the score over the period.
    ``window_deg``: search only ±this about the given spin (a spin the field already read);
    where the optimum lies at the window's edge the whole period is searched after all.
    """
    T0 = np.asarray(base_T_obj, float)
    sym = model.symmetry
    if sym.continuous or len(spin_points(model, cfg)[0]) < 16:
        return T0.copy(), None, {"views": 0, "contrast": None}
    sc = _Scorer(views, model, T0, cfg, list(others or []))
    info: dict = {"views": len(sc.views), "contrast": None}
    if len(sc.views) < cfg.spin_views_min:
        return T0.copy(), None, info
    half = min(180.0 / max(sym.order, 1), cfg.spin_search_deg)
    if window_deg is not None and window_deg < half:
        T, turn, info = _search(sc, T0, cfg, min(half, window_deg), half)
        if not info.get("at_edge"):
            return T, turn, {**info, "window_deg": window_deg}
        sc.delta = None
    return _search(sc, T0, cfg, half, half)


def _search(sc: _Scorer, T0: np.ndarray, cfg: FitConfig, half: float, period_half: float
            ) -> tuple[np.ndarray, float | None, dict]:
    """The spin search of :func:`refine_spin_views` over ±``half`` degrees (``period_half``: half
    the symmetry period, beyond which an optimum at the edge is no edge)."""
    info: dict = {"views": len(sc.views), "contrast": None}
    step = cfg.spin_views_step_deg
    grid = np.arange(-half, half + 1e-9, step)
    # the coarse grid on the views that see the most (it only has to find the basin), then the
    # fine steps on all of them
    nc = max(cfg.spin_views_min, cfg.spin_views_coarse)
    scores = {0.0: sc.score(0.0, nc)}   # first at the fitted spin: it solves the translation
    scores.update({float(a): sc.score(np.radians(a), nc) for a in grid if float(a) not in scores})
    best = min(scores, key=lambda a: scores[a])
    coarse = dict(scores)
    # the translation again, on all the views, at the coarse optimum (a start 15° off biases the
    # first one); then every 1° step within a coarse step of it (a walk downhill stopped at a
    # bump of the score's ripple, 3.7° short of the minimum on a streamed field)
    sc.delta = None
    scores = {best: sc.score(np.radians(best))}
    for a in np.arange(best - step + 1.0, best + step - 1.0 + 1e-9, 1.0):
        a = float(round(a, 6))
        if a not in scores:
            scores[a] = sc.score(np.radians(a))
    best = min(scores, key=lambda a: scores[a])
    lo_s, hi_s = scores.get(round(best - 1.0, 6)), scores.get(round(best + 1.0, 6))
    turn = best
    if lo_s is not None and hi_s is not None:
        curv = lo_s - 2 * scores[best] + hi_s
        if curv > 0:
            turn = best + 0.5 * (lo_s - hi_s) / curv
    contrast = (max(coarse.values()) - min(coarse.values())) / max(min(coarse.values()), 1e-9)
    info["contrast"] = round(float(contrast), 4)
    info["score"] = round(float(scores[best]), 5)
    if sc.delta is not None:
        info["translation_mm"] = [round(float(v) * 1e3, 3) for v in sc.delta]
    at_edge = half < period_half - 1e-6 and abs(best) >= half - 1e-6
    info["at_edge"] = bool(at_edge)
    if contrast < cfg.spin_views_min_contrast or at_edge:   # flat, or the optimum lies beyond the search
        return T0.copy(), None, info
    T = T0.copy()
    T[:3, :3] = T0[:3, :3] @ _rot_z(np.radians(turn))
    return T, float(turn), info


def compare_models(views: PosedViews, a: tuple[ObjectModel, np.ndarray], b: tuple[ObjectModel, np.ndarray],
                   cfg: FitConfig, others: list[tuple[trimesh.Trimesh, np.ndarray]] | None = None
                   ) -> tuple[float, float, int]:
    """(score of model a at its pose, of b at its, views): two fits of one cluster that the field
    cannot tell apart (an M8x25 socket screw and an M8x25 hex bolt lying down: round head or hex
    head, margins of 0.0003–0.001), scored on the same crops of the same views by the
    piecewise-constant colour model (module doc). Each crop holds both models' whole surfaces;
    the views are those that see a's. Lower is better; (nan, nan, n) with fewer than
    ``spin_views_min`` views."""
    (ma, Ta), (mb, Tb) = a, b
    both = np.concatenate([ma.points @ Ta[:3, :3].T + Ta[:3, 3], mb.points @ Tb[:3, :3].T + Tb[:3, 3]])
    sa = _Scorer(views, ma, Ta, cfg, list(others or []), points=(ma.points, ma.normals), crop_world=both)
    if len(sa.views) < cfg.spin_views_min:
        return float("nan"), float("nan"), len(sa.views)
    sb = _Scorer(None, mb, Tb, cfg, [], same_views_as=sa)
    return sa.score(0.0), sb.score(0.0), len(sa.views)
