"""Honest results (#24 item 4): a status is never ``ok`` beside a ≥ 5 mm / 5° error in sim, nor
when the spin is not observable or the margin is low; unexplained clusters are listed on screen."""

from __future__ import annotations

import asyncio
import json

import pytest
from test_tui_app import wait_for
from test_tui_fakecell import fake_cell, fake_result, table_rows

from fitngp.tui.app import make_app
from fitngp.tui.results import ResultsScreen, status_text

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def obj(**kw) -> dict:
    o = fake_result("nut_1", 0)  # margin 0.12, error 0.4 mm / 0.9°
    o.update(kw)
    return o


@pytest.mark.parametrize("changes, status", [
    ({}, "ok"),
    ({"error": {"translation_mm": 0.8, "rotation_deg": 7.9}}, "off vs truth"),
    ({"error": {"translation_mm": 5.0, "rotation_deg": 0.1}}, "off vs truth"),
    ({"error": {"translation_mm": 0.8, "rotation_deg": 4.9}}, "ok"),
    ({"spin_observable": False}, "check: spin"),
    ({"margin": 0.005}, "check"),
    ({"margin": 0.005, "error": {"translation_mm": 9.0, "rotation_deg": 1.0}}, "off vs truth"),
    ({"error": None}, "ok"),  # a real cell: no truth, the fit's own confidence
    ({"position_m": None, "reason": "no fit"}, "no fit"),
])
def test_status(changes, status):
    assert status_text(obj(**changes)).plain == status


def test_results_screen_lists_unexplained_clusters_and_off_objects(tmp_path):
    cell = fake_cell(tmp_path)
    cell.connect()
    cell.run_job()
    cell.results = [obj(), obj(name="bolt_1", error={"translation_mm": 0.7, "rotation_deg": 7.9})]
    (cell.run_dir / "fit_report.json").write_text(json.dumps({"unexplained": [
        {"centre_m": [0.41, -0.03, 0.005], "best_model": "m8_nut", "best_fitness": 0.21}]}))

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            app.show_results()
            await wait_for(pilot, lambda: isinstance(app.screen, ResultsScreen) and table_rows(app) == 2,
                           what="the results table")
            screen = app.screen
            text = str(screen.query_one("#unexplained").render())
            assert "1 unexplained cluster" in text and "410.0 -30.0 5.0 mm" in text and "m8_nut" in text
            title = str(screen.query_one("#results-title").render())
            assert "1 off vs truth" in title and "1 unexplained cluster" in title
            from textual.widgets import DataTable

            table = screen.query_one(DataTable)
            statuses = [str(table.get_row_at(i)[1]) for i in range(2)]
            assert statuses == ["ok", "off vs truth"]
    asyncio.run(main())


def test_the_fit_bar_counts_objects():
    from fitngp.cell.progress import Progress
    from fitngp.tui.widgets import progress_detail

    detail = progress_detail(Progress("fit", 2, 5, "fit", metrics={"proposals": 5, "fraction": 0.45}))
    assert detail.startswith("5 objects in one batch, 45%") and "/1000" not in detail


def test_the_overlay_follows_the_selected_object_cropped_to_it(tmp_path):
    import numpy as np
    from PIL import Image

    from fitngp.camera import cam_to_gl
    from fitngp.tui.results import overlay_crop

    run = tmp_path / "run"
    (run / "overlays").mkdir(parents=True)
    (run / "scan").mkdir()
    base_T_cam = np.eye(4)
    base_T_cam[:3, :3] = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]], float).T  # looking straight down
    base_T_cam[:3, 3] = [0.45, 0.0, 0.30]
    (run / "scan" / "transforms.json").write_text(json.dumps({
        "fl_x": 600.0, "fl_y": 600.0, "cx": 320.0, "cy": 240.0, "w": 640, "h": 480,
        "frames": [{"file_path": "images/frame_0000.png", "transform_matrix": cam_to_gl(base_T_cam).tolist()}]}))
    img = np.zeros((480, 640, 3), np.uint8)
    img[230:250, 410:430] = 255  # the object at x = 0.50 m: u = 320 + 600 * 0.05 / 0.3 = 420
    Image.fromarray(img).save(run / "overlays" / "overlay_0000.png")
    crop = overlay_crop(run, {"name": "nut_1", "position_m": [0.50, 0.0, 0.0]}, tmp_path / "crops")
    got = np.asarray(Image.open(crop))
    assert got.shape[:2] == (120, 160)
    ys, xs = np.nonzero(got[..., 0])
    assert abs(xs.mean() - 80) < 2 and abs(ys.mean() - 60) < 2  # centred on the object
    assert overlay_crop(run, {"name": "x", "position_m": [3.0, 0.0, 0.0]}, tmp_path / "crops") is None
