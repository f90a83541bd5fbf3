"""The ChArUco board: built from :class:`BoardConfig`, printable at true scale, and a synthetic
view of it (by homography) for previews and tests.

Board frame (OpenCV's): origin at the board's outer corner next to square (0, 0), x along the
columns, y along the rows, z = x × y — INTO the board, away from a camera that sees the printed
face. A board lying face up on the table therefore has its z pointing down (−z of the base).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fitngp.calibration.config import BoardConfig
from fitngp.errors import InputError


def dictionary(name: str):
    """The cv2.aruco dictionary called ``name`` (e.g. ``DICT_5X5_100``)."""
    import cv2

    value = getattr(cv2.aruco, name, None)
    if not name.startswith("DICT_") or not isinstance(value, int):
        known = ", ".join(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
        raise InputError(f"board.dictionary: unknown ArUco dictionary {name!r}; use one of {known}")
    return cv2.aruco.getPredefinedDictionary(value)


def make_board(cfg: BoardConfig):
    """The ``cv2.aruco.CharucoBoard`` that ``cfg`` describes (legacy pattern set as configured).

    Boards from old OpenCV or calib.io with an even row count need ``legacy_pattern: true``;
    without it OpenCV finds zero corners and says nothing (opencv #23152).
    """
    import cv2

    d = dictionary(cfg.dictionary)
    n_markers = (cfg.squares_x * cfg.squares_y) // 2
    if n_markers > d.bytesList.shape[0]:
        raise InputError(f"board: a {cfg.squares_x}×{cfg.squares_y} board needs {n_markers} markers but "
                         f"{cfg.dictionary} has {d.bytesList.shape[0]}; choose a larger dictionary")
    if cfg.marker_m >= cfg.square_m:
        raise InputError("board.marker_m: the marker must be smaller than the square")
    board = cv2.aruco.CharucoBoard((cfg.squares_x, cfg.squares_y), cfg.square_m, cfg.marker_m, d)
    board.setLegacyPattern(bool(cfg.legacy_pattern))
    return board


def board_size_m(cfg: BoardConfig) -> tuple[float, float]:
    """(width, height) of the chequered area, m."""
    return cfg.squares_x * cfg.square_m, cfg.squares_y * cfg.square_m


def corner_points(cfg: BoardConfig) -> np.ndarray:
    """(N, 3) inner (ChArUco) corners in the board frame, m, indexed by corner id."""
    return np.asarray(make_board(cfg).getChessboardCorners(), dtype=np.float64).reshape(-1, 3)


def board_texture(cfg: BoardConfig, px_per_m: float = 4000.0) -> np.ndarray:
    """(H, W, 3) uint8 RGB image of exactly the chequered area (no margin).

    Each square gets ``round(square_m * px_per_m)`` pixels, so the true scale is
    ``W / board_size_m(cfg)[0]`` pixels per metre. Pixel (u, v) (centres at integers) covers the
    board point ((u + 0.5) / scale, (v + 0.5) / scale, 0): the image's x is the board's x, its y
    the board's y. This is what a renderer pastes onto a planar patch of ``board_size_m(cfg)``.
    """
    import cv2

    # a whole number of pixels per square, so every square edge falls on a pixel edge
    px_sq = max(4, int(round(cfg.square_m * px_per_m)))
    w, h = px_sq * cfg.squares_x, px_sq * cfg.squares_y
    gray = make_board(cfg).generateImage((w, h), marginSize=0, borderBits=1)
    return np.ascontiguousarray(cv2.cvtColor(gray, cv2.COLOR_GRAY2RGB))


def write_printable(cfg: BoardConfig, path: str | Path, dpi: int = 300, margin_mm: float = 10.0,
                    pdf: bool = True) -> list[Path]:
    """Write the board at TRUE scale as PNG (with its DPI) and, if ``pdf``, as a PDF page.

    A 100 mm scale bar and the board's spec are printed under the board: measure the bar (and a
    square) after printing; print at 100 % ("actual size"), never "fit to page".
    Returns the files written.
    """
    import cv2
    from PIL import Image

    from fitngp.io import atomic_write_bytes

    path = Path(path)
    board = board_texture(cfg, dpi / 0.0254)[..., 0]
    px_per_m = board.shape[1] / board_size_m(cfg)[0]  # the exact scale after whole-pixel squares
    dpi_exact = px_per_m * 0.0254
    margin = int(round(margin_mm / 1000.0 * px_per_m))
    bar_len = int(round(0.1 * px_per_m))
    caption_h = int(round(0.018 * px_per_m))
    h = board.shape[0] + 2 * margin + caption_h
    w = max(board.shape[1] + 2 * margin, bar_len + 2 * margin)
    page = np.full((h, w), 255, np.uint8)
    page[margin:margin + board.shape[0], margin:margin + board.shape[1]] = board
    y0 = margin + board.shape[0] + int(0.004 * px_per_m)
    bar_h = max(2, int(0.0015 * px_per_m))
    page[y0:y0 + bar_h, margin:margin + bar_len] = 0
    text = (f"ChArUco {cfg.squares_x}x{cfg.squares_y}  square {cfg.square_m * 1000:.2f} mm  marker "
            f"{cfg.marker_m * 1000:.2f} mm  {cfg.dictionary}{'  legacy' if cfg.legacy_pattern else ''}"
            f"   bar = 100 mm  ({dpi_exact:.1f} dpi, print at 100 %)")
    scale = 0.0025 * px_per_m / 22.0
    cv2.putText(page, text, (margin, y0 + bar_h + int(0.008 * px_per_m)), cv2.FONT_HERSHEY_SIMPLEX,
                scale, 0, max(1, int(scale * 1.5)), cv2.LINE_AA)
    written = []
    import io

    buf = io.BytesIO()
    Image.fromarray(page).save(buf, format="PNG", dpi=(dpi_exact, dpi_exact))
    png = path.with_suffix(".png")
    atomic_write_bytes(png, buf.getvalue())
    written.append(png)
    if pdf:
        buf = io.BytesIO()
        # PIL writes the page at resolution=dpi, so the PDF's physical size is the board's true size
        Image.fromarray(page).convert("L").save(buf, format="PDF", resolution=dpi_exact)
        pdf_path = path.with_suffix(".pdf")
        atomic_write_bytes(pdf_path, buf.getvalue())
        written.append(pdf_path)
    return written


def render_board_view(cfg: BoardConfig, K: np.ndarray, cam_T_board: np.ndarray, size: tuple[int, int],
                      supersample: int = 2, background: int = 128, texture_px_per_m: float = 8000.0,
                      noise_std: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
    """Synthetic (H, W, 3) uint8 RGB view of the board by a pinhole camera (no distortion).

    ``K``: 3×3 intrinsics, ``cam_T_board``: the board's pose in the camera (OpenCV axes),
    ``size``: (width, height). Warped by the plane's homography at ``supersample``× and
    area-averaged down (anti-aliased), with optional Gaussian noise (std on 0..255).
    Used to preview a planned pose and to test detection without a renderer.
    """
    import cv2

    w, h = size
    s = int(supersample)
    tex = board_texture(cfg, texture_px_per_m)[..., 0]
    scale = tex.shape[1] / board_size_m(cfg)[0]
    # supersampled camera: pixel-centre convention, u_s = s * (u + 0.5) - 0.5
    S = np.array([[s, 0, (s - 1) / 2.0], [0, s, (s - 1) / 2.0], [0, 0, 1.0]])
    Ks = S @ np.asarray(K, float)
    R, t = cam_T_board[:3, :3], cam_T_board[:3, 3]
    if t[2] <= 0:
        raise InputError("render_board_view: the board is behind the camera")
    H_plane = Ks @ np.column_stack([R[:, 0], R[:, 1], t])  # board (x, y, 1) m → pixels
    tex_to_board = np.array([[1 / scale, 0, 0.5 / scale], [0, 1 / scale, 0.5 / scale], [0, 0, 1.0]])
    H = H_plane @ tex_to_board
    big = cv2.warpPerspective(tex, H, (w * s, h * s), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=background)
    img = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA).astype(np.float64)
    if noise_std > 0:
        rng = rng or np.random.default_rng(0)
        img += rng.normal(0.0, noise_std, img.shape)
    img = np.clip(np.round(img), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(np.repeat(img[..., None], 3, axis=2))


def board_pose_on_table(cfg: BoardConfig, centre: tuple[float, float, float] | np.ndarray,
                        yaw_deg: float = 0.0) -> np.ndarray:
    """``base_T_board`` of the board lying face up with its centre at ``centre`` (base, m) and its x
    axis turned ``yaw_deg`` from the base's x about the table normal (board z points down)."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix() @ np.diag([1.0, -1.0, -1.0])
    w, h = board_size_m(cfg)
    origin = np.asarray(centre, float) - R @ np.array([w / 2.0, h / 2.0, 0.0])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = origin
    return T
