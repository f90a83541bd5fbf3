"""Benchmark bookkeeping: stamps, a resumable result cache, Markdown tables and plots.

Each case's result is written to ``OUT/cases/<key>.json`` as soon as it is done, so a crashed or
interrupted benchmark continues where it stopped (cases already on disk are not rerun).
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from fitngp.io import atomic_write_json, atomic_write_text


def machine_stamp(device: str = "cpu") -> dict[str, Any]:
    """Date, machine (cores, CPU, device) and commit, for every result."""
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).resolve().parents[2], timeout=5).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        commit = "unknown"
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "cores": os.cpu_count(), "cpu": cpu,
            "device": device, "commit": commit, "python": platform.python_version()}


class CaseStore:
    """A folder of finished cases: ``get(key)`` the stored result (or None), ``put(key, result)``."""

    def __init__(self, out: Path):
        self.dir = Path(out) / "cases"
        self.dir.mkdir(parents=True, exist_ok=True)

    def path(self, key: str) -> Path:
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in key)
        return self.dir / f"{safe}.json"

    def get(self, key: str) -> dict | None:
        p = self.path(key)
        if p.is_file():
            try:
                return json.loads(p.read_text())
            except json.JSONDecodeError:
                return None
        return None

    def put(self, key: str, result: dict) -> dict:
        """Store ``result`` as the finished case ``key`` (atomically: a crash leaves the old one)."""
        result = {**result, "key": key}
        atomic_write_json(self.path(key), result)
        return result


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.2f}"
        return str(v)

    lines = ["| " + " | ".join(headers) + " |", "| " + " | ".join("---" for _ in headers) + " |"]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def write_report(out: Path, name: str, title: str, stamp: dict, sections: list[tuple[str, str]],
                 raw: dict) -> Path:
    """Write ``OUT/NAME.md`` (tables and plot links) and ``OUT/NAME.json`` (raw results)."""
    out.mkdir(parents=True, exist_ok=True)
    head = (f"# {title}\n\n{stamp['date']} · {stamp['cores']} cores ({stamp['cpu']}) · device {stamp['device']} · "
            f"commit {stamp['commit']}\n")
    body = "\n\n".join(f"## {h}\n\n{t}" for h, t in sections)
    md = out / f"{name}.md"
    atomic_write_text(md, head + "\n" + body + "\n")
    atomic_write_json(out / f"{name}.json", {"stamp": stamp, **raw})
    return md


def line_plot(path: Path, x: Sequence[float], series: dict[str, Sequence[float]], xlabel: str, ylabel: str,
              title: str, reference: dict[str, float] | None = None) -> Path:
    """A small PNG line plot (matplotlib, Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.6), dpi=110)
    for label, ys in series.items():
        ax.plot(list(x), list(ys), marker="o", label=label)
    for label, y in (reference or {}).items():
        ax.axhline(y, linestyle="--", color="grey", linewidth=1)
        ax.text(ax.get_xlim()[0], y, f" {label}", va="bottom", fontsize=8, color="grey")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
