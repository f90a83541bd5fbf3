"""The results screen: a table of the fitted objects and the selected object's silhouette overlay."""

from __future__ import annotations

import contextlib
import math
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from rich.text import Text
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal
from textual.screen import Screen
from textual.widgets import DataTable, Footer, Static

from fitngp.tui.images import ImagePane
from fitngp.tui.widgets import HELP_BINDING, QUIT_BINDING, STOP_BINDING

if TYPE_CHECKING:
    from textual import getters

    from fitngp.tui.app import FitngpApp

MARGIN_LOW = 0.02
"""Below this confidence margin the best pose barely beats the runner-up: the table says "check"."""

COLUMNS = ("position x y z mm", "rotation rx ry rz °", "fitness", "margin")
"""After name, status and (where the truth is known) the error, which stay visible at 80
columns; these and the model scroll to the right there."""
TRUTH_COLUMN = "vs truth"


def rotation_text(obj: dict) -> str:
    """The rotation as an axis-angle vector in degrees (the UR pendant's convention), from the quaternion."""
    q = obj.get("quaternion_xyzw")
    if q is None and "base_T_obj" in obj:
        from scipy.spatial.transform import Rotation

        q = Rotation.from_matrix(np.asarray(obj["base_T_obj"], float)[:3, :3]).as_quat()
    if q is None:
        return "—"
    x, y, z, w = (float(v) for v in q)
    if w < 0:
        x, y, z, w = -x, -y, -z, -w
    s = math.sqrt(x * x + y * y + z * z)
    angle = 2.0 * math.atan2(s, w)
    if s < 1e-12:
        return "0.0 0.0 0.0"
    k = math.degrees(angle) / s
    return " ".join(f"{v * k + 0.0:.1f}" for v in (x, y, z))


ERROR_OFF_MM = 5.0
ERROR_OFF_DEG = 5.0
"""Where the truth is known (the simulated cell): an error at or above either is "off", never "ok"."""


def status_text(obj: dict) -> Text:
    """The object's status, from the fit's own confidence and, where known, the truth:

    - the fit's reason (red) when it failed;
    - ``off vs truth`` (red) when the error against the ground truth is ≥ 5 mm or ≥ 5°;
    - ``check: spin`` (yellow) when the spin about the part's axis was not observable;
    - ``check`` (yellow) when the margin is below 0.02 (the runner-up pose fits almost as well);
    - ``ok`` (green) otherwise.
    """
    if obj.get("failed") or obj.get("status") == "failed" or obj.get("position_m") is None:
        return Text(str(obj.get("reason", "failed")), style="bold red")
    err = obj.get("error")
    if isinstance(err, dict):
        t, r = _float(err.get("translation_mm")), _float(err.get("rotation_deg"))
        if (t is not None and t >= ERROR_OFF_MM) or (r is not None and r >= ERROR_OFF_DEG):
            return Text("off vs truth", style="bold red")
    if obj.get("spin_observable") is False:
        return Text("check: spin", style="yellow")
    margin = _float(obj.get("margin"))
    if margin is not None and margin < MARGIN_LOW:
        return Text("check", style="yellow")
    return Text("ok", style="green")


def _float(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return None if math.isnan(f) else f


def unexplained_text(run_dir: Path | None) -> Text | None:
    """The clusters of density that no model explained (``fit_report.json``'s ``unexplained``)."""
    import json

    if run_dir is None:
        return None
    try:
        rep = json.loads((Path(run_dir) / "fit_report.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    items = rep.get("unexplained") if isinstance(rep, dict) else None
    if not items:
        return None
    text = Text(f"{len(items)} unexplained cluster{'s' if len(items) != 1 else ''} (something is there that "
                "no model fits — check the table):", style="bold yellow")
    for u in items:
        centre = " ".join(f"{1000.0 * float(v):.1f}" for v in u.get("centre_m", ()))
        why = u.get("why") or (f"best {u.get('best_model', '?')}, fitness {_num(u.get('best_fitness'), '.3f')}")
        text.append(f"\n  at {centre} mm: {why}", style="yellow")
    return text


def truth_text(obj: dict) -> str:
    """The error against the ground truth (simulated cell, ``fitngp fit --truth``), else empty."""
    err = obj.get("error")
    if isinstance(err, dict) and "translation_mm" in err:
        return f"{float(err['translation_mm']):.1f} mm {float(err.get('rotation_deg', float('nan'))):.1f}°"
    return ""


def position_text(obj: dict) -> str:
    pos = obj.get("position_m")
    if pos is None:
        return "—"
    return " ".join(f"{float(v) * 1000.0 + 0.0:.1f}" for v in pos)


def _num(v: Any, fmt: str) -> str:
    try:
        return format(float(v), fmt)
    except (TypeError, ValueError):
        return "—"


def overlay_for(run_dir: Path | None, name: str) -> Path | None:
    """The overlay image of object ``name`` in the run's ``overlays/`` (by name; else the first overlay)."""
    if run_dir is None:
        return None
    folder = Path(run_dir) / "overlays"
    if not folder.is_dir():
        return None
    pngs = sorted(folder.glob("*.png"))
    exact = [p for p in pngs if p.stem == name]
    named = exact or [p for p in pngs if name in p.stem]
    pick = named or pngs
    return pick[0] if pick else None


def _overlay_index(path: Path) -> int | None:
    try:
        return int(path.stem.rsplit("_", 1)[-1])
    except ValueError:
        return None


def overlay_crop(run_dir: Path | None, obj: dict, out_dir: Path, half_px: int = 60) -> Path | None:
    """The selected object's part of an overlay view (``overlays/overlay_<frame>.png``): the view
    where it is nearest the centre, cropped around its projection, so the pane shows that object
    large. None when the object, the overlays or the scan's poses are not there."""
    import json

    from PIL import Image

    from fitngp.camera import gl_to_cam

    pos = obj.get("position_m")
    if run_dir is None or pos is None:
        return None
    run_dir = Path(run_dir)
    try:
        tf = json.loads((run_dir / "scan" / "transforms.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    frames = tf.get("frames") or []
    best = None
    for path in sorted((run_dir / "overlays").glob("overlay_*.png")):
        i = _overlay_index(path)
        if i is None or not 0 <= i < len(frames):
            continue
        fr = frames[i]
        w, h = float(fr.get("w", tf.get("w", 0))), float(fr.get("h", tf.get("h", 0)))
        fx, fy = float(fr.get("fl_x", tf.get("fl_x", 0))), float(fr.get("fl_y", tf.get("fl_y", 0)))
        cx, cy = float(fr.get("cx", tf.get("cx", w / 2))), float(fr.get("cy", tf.get("cy", h / 2)))
        cam_T_base = np.linalg.inv(gl_to_cam(np.asarray(fr["transform_matrix"], float)))
        p = cam_T_base @ np.array([*map(float, pos), 1.0])
        if p[2] <= 1e-6 or not w or not h:
            continue
        u, v = fx * p[0] / p[2] + cx, fy * p[1] / p[2] + cy
        off = abs(u / w - 0.5) + abs(v / h - 0.5)
        if 0 <= u < w and 0 <= v < h and (best is None or off < best[0]):
            best = (off, path, u / w, v / h)
    if best is None:
        return None
    _, path, fu, fv = best
    img = Image.open(path)
    W, H = img.size
    half = max(8, int(half_px * W / 640))
    u, v = int(fu * W), int(fv * H)
    box = (max(0, u - half * 4 // 3), max(0, v - half), min(W, u + half * 4 // 3), min(H, v + half))
    out_dir.mkdir(parents=True, exist_ok=True)
    out = out_dir / f"{run_dir.name}-{obj.get('name', 'object')}-{path.stem}.png"
    img.crop(box).save(out)
    return out


def run_files(run_dir: Path | None) -> Text:
    if run_dir is None:
        return Text("no run folder", style="dim")
    run_dir = Path(run_dir)
    text = Text()
    text.append("run folder\n", style="bold")
    text.append(f"{run_dir}\n\n")
    names = []
    for name in ("poses.json", "report.md", "report.html", "report.json", "scan", "field", "overlays", "log.txt",
                 "run.log", "config.yaml"):
        if (run_dir / name).exists():
            names.append(name + ("/" if (run_dir / name).is_dir() else ""))
    text.append("\n".join(names) if names else "(empty)", style="dim")
    return text


class ResultsScreen(Screen):
    """The objects of the last run, their poses (mm, degrees) and the selected one's overlay."""

    if TYPE_CHECKING:  # the screen's app is always the FitngpApp (its cell, note, ...)
        app = getters.app(FitngpApp)

    _crops: tempfile.TemporaryDirectory[str] | None = None  # the selected object's overlay crops

    BINDINGS = [STOP_BINDING, QUIT_BINDING, HELP_BINDING, Binding("b", "back", "Back"),
                Binding("o", "back", "Operator", show=False)]

    def compose(self) -> ComposeResult:
        yield Static(" results ", id="results-title")
        yield DataTable(id="objects", cursor_type="row", zebra_stripes=True)
        yield Static(id="unexplained")
        with Horizontal(id="results-main"):
            yield ImagePane("overlay", renderer=self.app.image_renderer, empty="no overlay image", id="overlay")
            yield Static(id="files")
        yield Footer(compact=True, show_command_palette=False)  # ctrl+p: the ? help names it

    def on_mount(self) -> None:
        from textual.css.query import NoMatches

        with contextlib.suppress(NoMatches):  # the app closed while this screen was being mounted
            self.refresh_results()

    def refresh_results(self) -> None:
        cell = self.app.cell
        objects = list(getattr(cell, "results", None) or [])
        table = self.query_one(DataTable)
        table.clear(columns=True)
        truth = any(truth_text(o) for o in objects)
        table.add_columns("object", "status", *((TRUTH_COLUMN,) if truth else ()), *COLUMNS, "model")
        for i, obj in enumerate(objects):
            row = [str(obj.get("name", f"#{i}")), status_text(obj), *((truth_text(obj),) if truth else ()),
                   position_text(obj), rotation_text(obj), _num(obj.get("fitness"), ".3f"),
                   _num(obj.get("margin"), ".3f")]
            table.add_row(*row, str(obj.get("model", "")), key=str(i))
        n = len(objects)
        title = f" results: {n} object{'s' if n != 1 else ''} "
        if not objects:
            title += "— nothing was fitted; the report in the run folder says why "
        statuses = [status_text(o).plain for o in objects]
        off = sum(st == "off vs truth" for st in statuses)
        check = sum(st.startswith("check") for st in statuses)
        notes = [f"{off} off vs truth" if off else "", f"{check} to check" if check else ""]
        unexplained = unexplained_text(getattr(cell, "run_dir", None))
        if unexplained is not None:
            notes.append(unexplained.plain.split(" (")[0])
        if any(notes):
            title += "— " + ", ".join(x for x in notes if x) + " "
        self.query_one("#results-title", Static).update(Text(title, style="bold reverse"))
        box = self.query_one("#unexplained", Static)
        box.update(unexplained or "")
        box.display = unexplained is not None
        self.query_one("#files", Static).update(run_files(getattr(cell, "run_dir", None)))
        self.show_overlay(0 if objects else None)
        table.focus()

    def show_overlay(self, index: int | None) -> None:
        cell = self.app.cell
        objects = list(getattr(cell, "results", None) or [])
        pane = self.query_one("#overlay", ImagePane)
        if index is None or not 0 <= index < len(objects):
            pane.show(None)
            return
        run_dir = getattr(cell, "run_dir", None)
        obj = objects[index]
        named = overlay_for(run_dir, str(obj.get("name", "")))
        if named is not None and named.stem == str(obj.get("name", "")):
            pane.show(named)  # an overlay of this object alone
            return
        try:  # the object's part of a view that shows all of them, cropped to it
            crop = overlay_crop(run_dir, obj, self._crop_dir())
        except Exception:  # noqa: BLE001 - a broken image or pose file: the whole overlay instead
            crop = None
        pane.show(crop or named)

    def _crop_dir(self) -> Path:
        if self._crops is None:
            self._crops = tempfile.TemporaryDirectory(prefix="fitngp-overlay-")
        return Path(self._crops.name)

    def on_unmount(self) -> None:
        if self._crops is not None:
            self._crops.cleanup()
            self._crops = None

    def on_data_table_row_highlighted(self, event: DataTable.RowHighlighted) -> None:
        if event.row_key is not None and event.row_key.value is not None:
            self.show_overlay(int(event.row_key.value))

    def action_back(self) -> None:
        self.app.pop_screen()
