"""Which hand-eye the cell uses, and the record of its current calibration.

Saving a calibration (the wizard's save step, ``fitngp calibrate --headless``) records it as the
cell's current one: ``calibration.current`` (default ``runs/calibration/current.yaml`` under the
current folder) names the saved ``hand_eye.yaml`` with its date and residuals. The default
``camera.hand_eye_file: current`` reads that record, so the next job uses what was saved; any
other value names a hand-eye YAML directly, and an empty one means the nominal mount
(``camera.tcp_T_cam``). :func:`hand_eye_in_use` answers which one a job uses, for the scan's
camera poses, the operator screen and every report.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from fitngp.errors import InputError
from fitngp.io import atomic_write_text

CURRENT = "current"
"""``camera.hand_eye_file: current``: the cell's current calibration (``calibration.current``)."""

RECORD_FORMAT = "fitngp-current-calibration-1"


@dataclass(frozen=True)
class HandEyeInUse:
    """The hand-eye a job uses: a calibrated file (``path``) or the nominal mount (``path`` None)."""

    path: Path | None
    source: str
    """``current calibration`` / ``camera.hand_eye_file`` / ``nominal``"""
    date: str = ""
    method: str = ""
    residuals: dict[str, Any] = field(default_factory=dict)

    @property
    def nominal(self) -> bool:
        return self.path is None

    def age(self, now: _dt.datetime | None = None) -> str:
        """How old the calibration is, in words ("3 h", "12 days"); empty when unknown."""
        if not self.date:
            return ""
        try:
            when = _dt.datetime.fromisoformat(self.date)
        except ValueError:
            return ""
        if when.tzinfo is None:
            when = when.replace(tzinfo=_dt.timezone.utc)
        now = now or _dt.datetime.now(_dt.timezone.utc)
        s = max(0.0, (now - when).total_seconds())
        if s < 90:
            return "just now"
        if s < 5400:
            return f"{s / 60:.0f} min old"
        if s < 2 * 86400:
            return f"{s / 3600:.0f} h old"
        return f"{s / 86400:.0f} days old"

    def residual_text(self) -> str:
        r = self.residuals or {}
        parts = []
        if r.get("held_out_mm") is not None:
            parts.append(f"held-out {float(r['held_out_mm']):.2f} mm / {float(r.get('held_out_deg') or 0):.2f}°")
        if r.get("refined_reprojection_rms_px") is not None:
            parts.append(f"{float(r['refined_reprojection_rms_px']):.2f} px")
        return ", ".join(parts)

    def line(self, now: _dt.datetime | None = None) -> str:
        """One line for the operator: which file, when, how good; or that the nominal mount is used."""
        if self.nominal:
            return "hand-eye: NOMINAL (uncalibrated mount, camera.tcp_T_cam): run the calibration (k) first"
        bits = [x for x in (self.method, self.date.replace("T", " ")[:16] if self.date else "", self.age(now),
                            self.residual_text()) if x]
        return f"hand-eye: {self.path} ({self.source}" + (": " + ", ".join(bits) if bits else "") + ")"

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> HandEyeInUse:
        return cls(None if not d.get("file") else Path(d["file"]), str(d.get("source", "")),
                   str(d.get("date") or ""), str(d.get("method") or ""), dict(d.get("residuals") or {}))

    def short(self, now: _dt.datetime | None = None) -> str:
        """A few words for the device panel: "calibrated, 2 h old" or "NOMINAL (uncalibrated)"."""
        if self.nominal:
            return "NOMINAL (uncalibrated)"
        return "calibrated" + (f", {self.age(now)}" if self.age(now) else "")

    def as_dict(self) -> dict[str, Any]:
        return {"file": None if self.path is None else str(self.path), "source": self.source, "date": self.date,
                "method": self.method, "residuals": dict(self.residuals), "nominal": self.nominal}


def current_record_path(config: Any) -> Path:
    """Where the record of the cell's current calibration is (``calibration.current``)."""
    return config.output(config.calibration.current)


def record_current(config: Any, hand_eye_path: Path, intrinsics_path: Path | None = None) -> Path:
    """Make a saved calibration the cell's current one: write ``calibration.current``."""
    from fitngp.calibration.store import load_hand_eye

    he = load_hand_eye(hand_eye_path)
    doc = {"format": RECORD_FORMAT,
           "description": "the cell's current calibration (fitngp calibrate writes it on save; "
                          "camera.hand_eye_file: current reads it)",
           "hand_eye_file": str(Path(hand_eye_path).resolve()),
           "intrinsics_file": None if intrinsics_path is None else str(Path(intrinsics_path).resolve()),
           "date": he.date, "method": he.method,
           "residuals": {k: v for k, v in he.residuals.items() if not isinstance(v, (dict, list))}}
    path = current_record_path(config)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, yaml.safe_dump(doc, sort_keys=False))
    return path


def hand_eye_in_use(config: Any) -> HandEyeInUse:
    """The hand-eye a job on ``config`` uses (see the module docstring). Raises InputError when
    the config names a file that is not there, or the current record points at a missing file."""
    from fitngp.calibration.store import load_hand_eye

    name = str(config.camera.hand_eye_file or "").strip()
    if not name:
        return HandEyeInUse(None, "nominal")
    if name == CURRENT:
        record = current_record_path(config)
        if not record.is_file():
            return HandEyeInUse(None, "nominal")
        try:
            doc = yaml.safe_load(record.read_text(encoding="utf-8")) or {}
        except yaml.YAMLError as e:
            raise InputError(f"{record}: not valid YAML ({e}); calibrate again or delete it") from None
        target = doc.get("hand_eye_file") if isinstance(doc, dict) else None
        if not target:
            raise InputError(f"{record}: no hand_eye_file; calibrate again or delete it")
        path, source = Path(target), "current calibration"
    else:
        path, source = config.resolve(name), "camera.hand_eye_file"
    he = load_hand_eye(path)
    return HandEyeInUse(Path(path), source, he.date, he.method, dict(he.residuals))
