"""The operator screen's parts: device status, stage progress, the fault banner, the log."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from rich.text import Text
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.widgets import Label, ProgressBar, RichLog, Static

from fitngp.cell.machine import Fault, State
from fitngp.cell.progress import LogLine, Progress
from fitngp.drivers.base import Arm, Camera, Gripper

if TYPE_CHECKING:
    from textual import getters
    from textual.screen import Screen as _MixedInto

    from fitngp.tui.app import FitngpApp
else:
    _MixedInto = object

STOP_BINDING = Binding("space", "app.stop", "STOP", key_display="space/esc")
"""First in every screen's BINDINGS so that STOP comes first in the footer: the App's priority
binding for the same key replaces it in place (and is the one that acts)."""

QUIT_BINDING = Binding("ctrl+q", "app.quit", "Quit", key_display="^q")
HELP_BINDING = Binding("question_mark", "app.help", "Help", key_display="?")
"""Second and third on every screen, so that at 80 columns the footer keeps them (the screen's
own keys follow; the last ones are cut first)."""

class ExplainsDisabledKeys(_MixedInto):
    """Mixin for a screen: a key whose action is disabled now (``check_action`` returned None, so
    the footer shows it dimmed) says why when pressed, in a notification and in the log, instead
    of doing nothing. The screen answers :meth:`why_disabled` for its actions."""

    if TYPE_CHECKING:  # a screen of the FitngpApp (its cell, note, ...)
        app = getters.app(FitngpApp)

    def why_disabled(self, action: str) -> str | None:
        return None

    def on_key(self, event) -> None:
        for binding in getattr(self, "BINDINGS", ()):
            if not isinstance(binding, Binding) or event.key not in binding.key.split(","):
                continue
            if self.check_action(binding.action, ()) is not None:
                continue
            reason = self.why_disabled(binding.action)
            if reason:
                event.stop()
                self.app.note(f"{binding.description}: {reason}", "warning")
                self.app.notify(reason, title=f"{binding.description} is not available", severity="warning",
                                timeout=5)
            return


STAGE_TITLES = {"calibrate": "calibrate", "scan": "scan", "field": "field", "propose": "propose",
                "fit": "fit", "rescan": "rescan", "report": "report"}
"""Stage rows in the order shown; a stage not named here gets a row when it first reports."""

LOGGED_STAGES = ("report",)
"""Stages too short for a bar: their progress goes to the log."""

STATE_STYLE = {
    State.IDLE: "dim", State.CONNECTING: "yellow", State.READY: "green", State.CALIBRATING: "cyan",
    State.SCANNING: "cyan", State.PAUSED: "yellow", State.RECONSTRUCTING: "cyan", State.PROPOSING: "cyan",
    State.FITTING: "cyan", State.RESCANNING: "cyan", State.DONE: "bold green", State.FAULT: "bold red",
    State.STOPPED: "bold red",
}


def _connected(device: Arm | Camera | Gripper | None) -> bool | None:
    if device is None:
        return None
    try:
        return bool(device.is_connected)
    except Exception:  # noqa: BLE001 - a broken driver shows as disconnected
        return False


def device_lines(arm: Arm | None, camera: Camera | None, gripper: Gripper | None) -> Text:
    """One line per device: a coloured dot, its name and what it is doing."""
    out = Text()
    for name, dev in (("arm", arm), ("camera", camera), ("gripper", gripper)):
        conn = _connected(dev)
        if conn is None:
            dot, style, what = "○", "dim", "not configured"
        elif not conn:
            dot, style, what = "●", "red", "disconnected"
        else:
            dot, style, what = "●", "green", "connected"
        if name == "arm" and conn and arm is not None:
            try:
                status = arm.status()
                what = getattr(status, "value", str(status)).replace("_", " ")
                if what not in ("ok", "moving"):
                    style = "red"
            except Exception:  # noqa: BLE001 - status() never raises by contract; be safe anyway
                what = "status unknown"
        out.append(f"{dot} ", style=style)
        out.append(f"{name:<9}")
        out.append(f"{what}\n", style=style if style != "green" else "")
    out.rstrip()
    return out


def format_eta(eta_s: float | None) -> str:
    if eta_s is None:
        return ""
    eta_s = max(0.0, eta_s)
    return f"ETA {int(eta_s // 60)}:{int(eta_s % 60):02d}" if eta_s >= 60 else f"ETA {eta_s:.0f}s"


def progress_detail(p: Progress) -> str:
    """What a stage is doing, in a few words: the view, the step and held-out PSNR, the object."""
    m = p.metrics or {}
    parts: list[str] = []
    if p.stage == "scan":
        if p.n:
            parts.append(f"view {p.k}/{p.n}")
        view = m.get("view_index", m.get("view"))
        if view is not None and int(view) != p.k - 1 and not p.message:  # the plan's viewpoint
            parts.append(f"viewpoint #{view}")
        if "elevation_deg" in m and "azimuth_deg" in m:
            parts.append(f"el {float(m['elevation_deg']):.0f}° az {float(m['azimuth_deg']):.0f}°")
    elif p.stage == "field":
        # the real field stage reports k/n as a fraction of its budget and the step as a metric
        if "step" in m:
            parts.append(f"step {int(m['step'])}")
        elif p.n:
            parts.append(f"step {p.k}/{p.n}")
        psnr = next((m[k] for k in ("heldout_psnr", "held_out_psnr", "val_psnr", "psnr") if k in m), None)
        if psnr is not None:
            parts.append(f"held-out PSNR {float(psnr):.1f} dB")
    elif p.stage == "fit":
        if "fraction" in m and p.n:  # the real fit: every object in one batch
            parts.append(f"{p.n} object{'s' if p.n != 1 else ''} in one batch, {float(m['fraction']):.0%}")
        elif p.n:
            parts.append(f"object {p.k}/{p.n}")
        if "object" in m:
            parts.append(str(m["object"]))
        if "fitness" in m:
            parts.append(f"fitness {float(m['fitness']):.3f}")
    elif p.n:
        parts.append(f"{p.k}/{p.n}")
    if p.message:
        parts.append(p.message)
    eta = format_eta(p.eta_s) if p.k < p.n else ""
    if eta:  # right after the count, so a narrow row cuts the planner's message, not the ETA
        parts.insert(min(1, len(parts)), eta)
    return " · ".join(parts)


class StageRow(Vertical):
    """One stage: its name, a bar and a line of detail."""

    DEFAULT_CSS = """
    StageRow { height: 2; }
    StageRow > Horizontal { height: 1; }
    StageRow .stage-name { width: 8; }
    StageRow ProgressBar { width: 1fr; }
    StageRow ProgressBar Bar { width: 1fr; }
    StageRow .stage-detail {
        height: 1; color: $text-muted; padding-left: 8; text-wrap: nowrap; text-overflow: ellipsis;
    }
    """

    def __init__(self, stage: str, **kw) -> None:
        super().__init__(id=f"stage-{stage}", classes="stage-row", **kw)
        self.stage = stage
        self._pending: Progress | None = None
        self._last: Progress | None = None  # the latest progress shown (for finish())

    def compose(self) -> ComposeResult:
        with Horizontal():
            yield Label(STAGE_TITLES.get(self.stage, self.stage), classes="stage-name")
            # total=1 rather than None: an indeterminate bar animates (and breaks snapshots)
            yield ProgressBar(total=1, show_eta=False, show_percentage=True)
        yield Static("waiting", classes="stage-detail")

    def on_mount(self) -> None:
        if self._pending is not None:  # progress that arrived before the row was composed
            self.show(self._pending)

    def show(self, p: Progress) -> None:
        if not self.is_mounted or not self.query(ProgressBar):
            self._pending = p
            return
        self._pending = None
        self._last = p
        bar = self.query_one(ProgressBar)
        if p.n:
            frac = (p.metrics or {}).get("fraction")
            bar.update(total=p.n, progress=float(frac) * p.n if frac is not None else p.k)
        self.query_one(".stage-detail", Static).update(progress_detail(p) or "running")

    def reset(self) -> None:
        self._last = None
        if not self.query(ProgressBar):
            return
        self.query_one(ProgressBar).update(total=1, progress=0)
        self.query_one(".stage-detail", Static).update("waiting")

    def finish(self) -> None:
        """The job is done: the bar full, "done" and the stage's last figures (no ETA, no phase)."""
        if not self.query(ProgressBar):
            return
        last = getattr(self, "_last", None)
        if last is None:
            return  # the stage did not run in this job (e.g. skipped on resume): leave it
        bar = self.query_one(ProgressBar)
        bar.update(total=max(1, last.n), progress=max(1, last.n))
        done = Progress(last.stage, last.n, last.n, "", None, dict(last.metrics or {}))
        done.metrics.pop("fraction", None)
        detail = progress_detail(done)
        self.query_one(".stage-detail", Static).update("done" + (f" · {detail}" if detail else ""))


class StageBars(Vertical):
    """A progress row per stage."""

    DEFAULT_CSS = "StageBars { height: auto; }"

    def __init__(self, stages: tuple[str, ...], **kw) -> None:
        super().__init__(**kw)
        self.stages = tuple(s for s in stages if s not in LOGGED_STAGES)

    def compose(self) -> ComposeResult:
        for s in self.stages:
            yield StageRow(s)

    def row(self, stage: str) -> StageRow:
        rows = self.query(f"#stage-{stage}")
        if rows:
            return rows.first(StageRow)
        row = StageRow(stage)
        self.mount(row)
        return row

    def show(self, p: Progress) -> None:
        self.row(p.stage).show(p)

    def reset(self) -> None:
        for row in self.query(StageRow):
            row.reset()

    def finish(self) -> None:
        for row in self.query(StageRow):
            row.finish()


def resume_hint(hint: str) -> str:
    """The driver's hint ("clear it on the pendant, then resume") with the key that resumes."""
    hint = hint.strip().rstrip(".") or "fix the cause"
    for tail in (", then resume", " then resume", ", then retry", " then retry"):
        if hint.endswith(tail):
            return hint[: -len(tail)] + ", then press r to resume"
    return hint + "; then press r to resume"


PENDING_TEXT = {
    "pausing": "PAUSING… waiting for the {stage} stage to reach its next safe point (between views, "
               "between training steps). STOP (space) halts the arm at once.",
    "stopping": "STOPPING… the arm is halted; waiting for the {stage} stage to end at its next check. "
                "r resumes once it has (please wait).",
    "aborting": "ABORTING… waiting for the {stage} stage to end; the run folder keeps what was done.",
}


def banner_text(state: State, fault: Fault | None, pending: tuple[str, str] | None = None) -> tuple[str, str] | None:
    """(css class, text) of the banner for ``state``, or None when no banner is due. ``pending``
    (:meth:`fitngp.cell.cell.Cell.pending`): a pause / stop / abort still waiting for its stage."""
    if pending is not None:
        what, stage = pending
        return ("paused" if what == "pausing" else "stopped", PENDING_TEXT[what].format(stage=stage))
    if state is State.FAULT:
        cause = fault.cause if fault else "a device fault"
        return ("fault", f"FAULT: {cause}\n{resume_hint(fault.hint if fault else '')} (a aborts)")
    if state is State.STOPPED:
        return ("stopped", "STOPPED by the operator: the arm is halted.\n"
                           "Press r to resume (re-plans from where the arm is) or a to abort.")
    if state is State.PAUSED:
        return ("paused", "PAUSED at a safe point. Press r to resume or a to abort.")
    return None


class FaultBanner(Static):
    """A banner saying what went wrong and what to do; hidden while all is well."""

    DEFAULT_CSS = """
    FaultBanner { display: none; height: auto; padding: 0 1; text-style: bold; }
    FaultBanner.fault { display: block; background: $error; color: $text; }
    FaultBanner.stopped { display: block; background: $error-darken-1; color: $text; }
    FaultBanner.paused { display: block; background: $warning-darken-2; color: $text; }
    FaultBanner.offer { display: block; background: $primary-darken-2; color: $text; }
    FaultBanner.warning { display: block; background: $warning-darken-3; color: $text; }
    """

    def offer(self, text: str) -> None:
        """A run waiting to be resumed (shown only when no fault banner is due)."""
        if not any(self.has_class(c) for c in ("fault", "stopped", "paused")):
            self.add_class("offer")
            self.update(text)

    def warn(self, text: str) -> None:
        """A standing warning (the nominal hand-eye), shown only when no other banner is due."""
        if not any(self.has_class(c) for c in ("fault", "stopped", "paused", "offer")):
            self.add_class("warning")
            self.update(text)

    def show(self, state: State, fault: Fault | None, pending: tuple[str, str] | None = None) -> None:
        self.remove_class("fault", "stopped", "paused", "offer", "warning")
        banner = banner_text(state, fault, pending)
        if banner is None:
            self.update("")
            return
        self.add_class(banner[0])
        self.update(banner[1])


class CellLog(RichLog):
    """The operator's log: time, level and message."""

    DEFAULT_CSS = "CellLog { height: 1fr; min-height: 3; }"

    def __init__(self, **kw) -> None:
        super().__init__(wrap=True, markup=False, highlight=False, max_lines=2000, **kw)

    def add(self, line: LogLine) -> None:
        stamp = time.strftime("%H:%M:%S", time.localtime(line.time))
        style = {"warning": "yellow", "error": "bold red"}.get(line.level, "")
        text = Text(f"{stamp} ", style="dim")
        text.append(line.message, style=style)
        self.write(text)
