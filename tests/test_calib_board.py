"""The ChArUco board: built from config, printable at true scale, legacy pattern honoured."""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest
from PIL import Image

from fitngp.calibration.board import (
    board_pose_on_table,
    board_size_m,
    board_texture,
    corner_points,
    make_board,
    write_printable,
)
from fitngp.calibration.config import BoardConfig
from fitngp.calibration.detect import detect_board, rejection_reason
from fitngp.errors import InputError


def test_board_from_config_has_the_configured_geometry():
    cfg = BoardConfig()
    board = make_board(cfg)
    assert board.getChessboardSize() == (7, 5)
    assert board.getSquareLength() == pytest.approx(0.03)
    assert board.getMarkerLength() == pytest.approx(0.022)
    pts = corner_points(cfg)
    assert pts.shape == (6 * 4, 3)
    assert pts[:, 0].max() == pytest.approx(0.18) and pts[:, 1].max() == pytest.approx(0.12)
    assert make_board(replace(cfg, squares_y=4, legacy_pattern=True)).getLegacyPattern()


def test_bad_board_configs_are_refused_with_the_fix():
    with pytest.raises(InputError, match="unknown ArUco dictionary"):
        make_board(BoardConfig(dictionary="DICT_NOPE"))
    with pytest.raises(InputError, match="larger dictionary"):
        make_board(BoardConfig(squares_x=20, squares_y=20, dictionary="DICT_4X4_50"))


def test_texture_maps_pixels_to_board_metres():
    cfg = BoardConfig()
    tex = board_texture(cfg, 4000)
    w, h = board_size_m(cfg)
    assert tex.shape == (round(h * 4000), round(w * 4000), 3) and tex.dtype == np.uint8
    # square (0, 0) is black in OpenCV's ChArUco layout; square (1, 0) holds marker 0 on white
    assert tex[10, 10, 0] == 0 and tex[5, 125, 0] == 255


def test_legacy_pattern_flag_decides_whether_an_even_row_board_is_found():
    legacy = BoardConfig(squares_x=6, squares_y=4, legacy_pattern=True)
    img = np.pad(board_texture(legacy, 3000), ((40, 40), (40, 40), (0, 0)), constant_values=255)
    assert detect_board(img, legacy).n_corners == 5 * 3
    modern = replace(legacy, legacy_pattern=False)
    det = detect_board(img, modern)
    assert det.n_corners == 0 and det.n_markers > 0
    assert "legacy_pattern: true" in rejection_reason(det, modern, 8)


def test_printable_is_at_true_scale_and_detectable(tmp_path):
    cfg = BoardConfig()
    files = write_printable(cfg, tmp_path / "board", dpi=200)
    png, pdf = files
    with Image.open(png) as im:
        dpi = im.info["dpi"][0]
        arr = np.asarray(im.convert("RGB"))
    px_per_mm = dpi / 25.4
    # the board's width in pixels is its true width at the stated DPI (within half a pixel per edge)
    top = arr[: arr.shape[0] // 2, :, 0]  # board only (the caption and scale bar are below it)
    dark_cols = np.where((top < 128).any(axis=0))[0]
    assert (dark_cols[-1] - dark_cols[0] + 1) / px_per_mm == pytest.approx(board_size_m(cfg)[0] * 1000, abs=1.0)
    assert detect_board(arr, cfg).n_corners == 24
    # the PDF page is the PNG's size in points (1/72 in) → printed at 100 % it is true size
    box = [float(x) for x in re.search(rb"/MediaBox\s*\[([^\]]+)\]", pdf.read_bytes()).group(1).split()]
    assert (box[2] - box[0]) / 72 * 25.4 == pytest.approx(arr.shape[1] / px_per_mm, rel=1e-3)


def test_board_on_table_lies_face_up_at_its_centre():
    cfg = BoardConfig()
    T = board_pose_on_table(cfg, (0.45, 0.0, 0.0), yaw_deg=30.0)
    w, h = board_size_m(cfg)
    centre = T @ np.array([w / 2, h / 2, 0, 1])
    assert np.allclose(centre[:3], [0.45, 0, 0])
    assert np.allclose(T[:3, 2], [0, 0, -1])  # board z into the table
    assert np.degrees(np.arctan2(T[1, 0], T[0, 0])) == pytest.approx(30.0)
