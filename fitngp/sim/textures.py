"""Anti-aliased procedural textures for the table: graph paper and printed patches.

Aliasing is the renderer's main enemy: a 1 mm grid seen at ~0.5 mm per pixel flickers from view
to view at one sample per pixel, and a radiance field trained on views that disagree learns fog.
So every texture here is filtered over the pixel's footprint on the surface:

- the grid lines analytically: a box filter of a periodic line pattern over an interval has a
  closed form (:func:`line_coverage`), exact at any distance and angle;
- printed marks and patch images through a mip-map pyramid with trilinear lookup
  (:class:`MipTexture`), the level chosen from the footprint as GPUs do.
"""

from __future__ import annotations

import functools

import numpy as np

from fitngp.sim.scene import Paper

PAPER_RGB = np.array([0.86, 0.87, 0.83])       # linear albedo of the paper
MINOR_INK = np.array([0.45, 0.68, 0.62])       # 1 mm lines: light blue-green
MAJOR_INK = np.array([0.22, 0.48, 0.45])       # 10 mm lines, bolder
PRINT_INK = np.array([0.05, 0.05, 0.06])       # black print
TABLE_RGB = np.array([0.30, 0.22, 0.15])       # the table around the sheet (wood)
MINOR = (1e-3, 0.10e-3, 0.55)                  # period m, line width m, ink strength
MAJOR = (10e-3, 0.30e-3, 0.85)
TEXEL = 0.25e-3                                # print texture resolution, m
LOD_BIAS = -0.5                                # mip level offset: trilinear mips blur ~2x a box, so sharpen


def _cum(x: np.ndarray, period: float, width: float) -> np.ndarray:
    """∫ of the line indicator (lines of ``width`` centred on multiples of ``period``) from a fixed origin."""
    s = x / period + (width / period) / 2.0
    k = np.floor(s)
    return k * width + np.minimum((s - k) * period, width)


def line_coverage(x: np.ndarray, w: np.ndarray, period: float, width: float) -> np.ndarray:
    """Fraction of the interval [x − w/2, x + w/2] covered by lines of ``width`` every ``period``.

    The exact box filter of the pattern: with ``w`` the pixel footprint, the grid neither aliases
    nor blurs more than a perfect pixel would.
    """
    w = np.maximum(w, 1e-9)
    return (_cum(x + w / 2, period, width) - _cum(x - w / 2, period, width)) / w


def step_coverage(x: np.ndarray, w: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Fraction of [x − w/2, x + w/2] inside [lo, hi] (anti-aliased sheet edges)."""
    w = np.maximum(w, 1e-9)
    return np.clip((np.minimum(x + w / 2, hi) - np.maximum(x - w / 2, lo)) / w, 0.0, 1.0)


class MipTexture:
    """An image on a plane rectangle, sampled trilinearly from a mip pyramid.

    ``image``: (H, W) or (H, W, C) float32; texel ``(0, 0)``'s top-left corner is at plane
    coordinate ``origin``; ``texel``: texel size (m) in x (columns) and y (rows).
    """

    def __init__(self, image: np.ndarray, origin: tuple[float, float], texel: tuple[float, float]):
        import cv2

        img = np.asarray(image, np.float32)
        self.channels = 1 if img.ndim == 2 else img.shape[2]
        self.origin = origin
        self.texel = texel
        self.levels = [img]
        while min(self.levels[-1].shape[:2]) > 2:
            half = cv2.resize(self.levels[-1], None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
            self.levels.append(np.asarray(half, np.float32))

    def sample(self, x: np.ndarray, y: np.ndarray, footprint: np.ndarray, border: float = 0.0) -> np.ndarray:
        """Values at plane points ``x, y`` (N,) filtered over ``footprint`` (N,) m; (N, C)."""

        n = len(x)
        out = np.zeros((n, self.channels), np.float32)
        if n == 0:
            return out
        lod = np.log2(np.maximum(footprint / min(self.texel), 1e-6)) + LOD_BIAS
        lod = np.clip(lod, 0.0, len(self.levels) - 1.0)
        l0 = np.floor(lod).astype(int)
        frac = (lod - l0).astype(np.float32)
        u = (x - self.origin[0]) / self.texel[0]
        v = (y - self.origin[1]) / self.texel[1]
        lo, hi = int(l0.min()), int(l0.max())
        for level in range(lo, hi + 1):
            idx = np.arange(n) if lo == hi else np.nonzero(l0 == level)[0]
            if not len(idx):
                continue
            f = frac[idx, None]
            for lv, wgt in ((level, 1.0 - f), (level + 1, f)):
                if lv >= len(self.levels):
                    continue
                sc = 2.0 ** lv
                out[idx] += _remap(self.levels[lv], u[idx] / sc - 0.5, v[idx] / sc - 0.5, border) * wgt
        return out


def _remap(img: np.ndarray, mx: np.ndarray, my: np.ndarray, border: float) -> np.ndarray:
    """Bilinear lookups at (N,) texel coordinates (cv2.remap wants maps under 32767 rows)."""
    import cv2

    n = len(mx)
    cols = 4096
    rows = -(-n // cols)
    pad = rows * cols - n
    fx = np.concatenate([mx, np.zeros(pad)]).astype(np.float32).reshape(rows, cols)
    fy = np.concatenate([my, np.zeros(pad)]).astype(np.float32).reshape(rows, cols)
    val = cv2.remap(img, fx, fy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=border)
    return val.reshape(rows * cols, -1)[:n]


@functools.lru_cache(maxsize=8)
def print_texture(paper: Paper) -> MipTexture:
    """The sheet's printed marks (ink coverage 0..1): a coordinate label every 20 mm and random
    dots, rings, crosses and letters, so no two patches of the grid look alike."""
    import cv2

    w_px, h_px = int(round(paper.size[0] / TEXEL)), int(round(paper.size[1] / TEXEL))
    img = np.zeros((h_px, w_px), np.uint8)
    rng = np.random.default_rng(paper.seed + 1000)
    mm = 1e-3 / TEXEL  # texels per mm
    # coordinate labels (cm from the sheet's corner) in the cells, 2 mm tall
    for iy, y in enumerate(np.arange(20, paper.size[1] * 1000 - 5, 20)):
        for ix, x in enumerate(np.arange(20, paper.size[0] * 1000 - 5, 20)):
            txt = f"{ix + 1}{chr(65 + iy % 26)}"
            org = (int((x + 1.2) * mm), int((y - 1.2) * mm))
            cv2.putText(img, txt, org, cv2.FONT_HERSHEY_SIMPLEX, 0.35 * mm / 4, 255,
                        max(1, int(0.3 * mm)), cv2.LINE_AA)
    # random marks: something different in every few square centimetres
    n_marks = int(paper.size[0] * paper.size[1] * 1e4 * 1.2)
    for _ in range(n_marks):
        cx, cy = int(rng.uniform(0, w_px)), int(rng.uniform(0, h_px))
        size = rng.uniform(0.6, 3.0) * mm
        kind = rng.integers(0, 5)
        th = max(1, int(rng.uniform(0.2, 0.5) * mm))
        if kind == 0:
            cv2.circle(img, (cx, cy), int(size / 2), 255, -1, cv2.LINE_AA)
        elif kind == 1:
            cv2.circle(img, (cx, cy), int(size), 255, th, cv2.LINE_AA)
        elif kind == 2:
            s = int(size)
            cv2.line(img, (cx - s, cy - s), (cx + s, cy + s), 255, th, cv2.LINE_AA)
            cv2.line(img, (cx - s, cy + s), (cx + s, cy - s), 255, th, cv2.LINE_AA)
        elif kind == 3:
            a = rng.uniform(0, np.pi)
            r = size * 1.5
            p0 = (int(cx - r * np.cos(a)), int(cy - r * np.sin(a)))
            p1 = (int(cx + r * np.cos(a)), int(cy + r * np.sin(a)))
            cv2.line(img, p0, p1, 255, th, cv2.LINE_AA)
        else:
            cv2.putText(img, chr(int(rng.integers(65, 91))), (cx, cy), cv2.FONT_HERSHEY_SIMPLEX,
                        size / 22.0, 255, th, cv2.LINE_AA)
    x0 = paper.centre[0] - paper.size[0] / 2
    y0 = paper.centre[1] - paper.size[1] / 2
    return MipTexture(img.astype(np.float32) / 255.0, (x0, y0), (TEXEL, TEXEL))


@functools.lru_cache(maxsize=4)
def table_texture(seed: int) -> MipTexture:
    """Low-contrast wood-like grain for the table outside the sheet (2 × 2 m, 2 mm texels)."""
    import cv2

    rng = np.random.default_rng(seed + 2000)
    n = 1000
    noise = rng.normal(size=(n, n // 8)).astype(np.float32)
    grain = cv2.resize(noise, (n, n), interpolation=cv2.INTER_CUBIC)
    grain = cv2.GaussianBlur(grain, (0, 0), 1.5)
    tex = 1.0 + 0.18 * grain / (np.abs(grain).max() + 1e-6)
    return MipTexture(tex, (-1.0, -1.0), (2e-3, 2e-3))


def paper_albedo(x: np.ndarray, y: np.ndarray, wx: np.ndarray, wy: np.ndarray, paper: Paper) -> np.ndarray:
    """Linear RGB albedo (N, 3) of the table at base-frame points ``x, y`` (N,), box-filtered over a
    footprint of ``wx`` × ``wy`` metres."""
    rel_x = x - (paper.centre[0] - paper.size[0] / 2)
    rel_y = y - (paper.centre[1] - paper.size[1] / 2)
    on = step_coverage(rel_x, wx, 0.0, paper.size[0]) * step_coverage(rel_y, wy, 0.0, paper.size[1])
    alb = np.empty((len(x), 3))
    alb[:] = PAPER_RGB
    for period, width, strength, ink in ((*MINOR, MINOR_INK), (*MAJOR, MAJOR_INK)):
        cx = line_coverage(rel_x, wx, period, width)
        cy = line_coverage(rel_y, wy, period, width)
        cov = (cx + cy - cx * cy)[:, None] * strength
        alb *= 1.0 - cov + cov * ink
    ink_cov = print_texture(paper).sample(x, y, np.maximum(wx, wy))[:, :1] * 0.95
    alb *= 1.0 - ink_cov + ink_cov * PRINT_INK
    if np.any(on < 1.0):
        table = TABLE_RGB * table_texture(paper.seed).sample(x, y, np.maximum(wx, wy), border=1.0)
        alb = alb * on[:, None] + table * (1.0 - on[:, None])
    return alb
