"""The default job on a loaded machine: a process burns one core for the whole job.

The field's budget is a step count, so a busy machine gets the same field later, not a worse
one; if the wall-clock cap (``field.budget_s``) ends training first, the step gate fails the
job loudly (the run ends in the cell's ``fault`` state, exit 1, with the gate's message). Either
outcome is correct; "done" with a wrong or empty result is not. This script
runs ``fitngp run --headless --sim`` (the operator's job, the simulated cell) beside a burner
and prints which it was.

    .venv/bin/python bench/loaded_check.py                         # config/demo.yaml, ~6-10 min
    .venv/bin/python bench/loaded_check.py --set field.budget_s=60 # a cap that bites: "failed"

It needs the integrator's calibration first (``make demo`` runs it), as the demo config names
``runs/calibration/hand_eye.yaml``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _burn(stop) -> None:  # pragma: no cover - a busy loop in a child process
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x += 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "config" / "demo.yaml"))
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override one config key (repeatable)")
    ap.add_argument("--burners", type=int, default=1, help="busy processes beside the job")
    a = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="fitngp_loaded_"))
    cfg = work / "cell.yaml"
    lines = [f"extends: {Path(a.config).resolve()}"]
    by_section: dict[str, list[str]] = {}
    for kv in a.set:
        key, _, value = kv.partition("=")
        section, _, name = key.partition(".")
        by_section.setdefault(section, []).append(f"  {name}: {value}")
    for section, items in by_section.items():
        lines += [f"{section}:", *items]
    cfg.write_text("\n".join(lines) + "\n")
    stop = mp.Event()
    burners = [mp.Process(target=_burn, args=(stop,), daemon=True) for _ in range(a.burners)]
    for b in burners:
        b.start()
    t0 = time.time()
    try:
        proc = subprocess.run([sys.executable, "-m", "fitngp.cli", "run", "--headless", "--sim", "--config", str(cfg),
                               "--out", str(work / "runs")], cwd=ROOT, capture_output=True, text=True)
    finally:
        stop.set()
        for b in burners:
            b.join(5)
    wall = time.time() - t0
    runs = sorted(p for p in (work / "runs").glob("*") if (p / "run.json").is_file())
    if not runs:
        print(proc.stdout[-2000:], proc.stderr[-2000:], sep="\n")
        print(f"no run folder under {work / 'runs'} (exit {proc.returncode})")
        return 1
    run = runs[-1]
    meta = json.loads((run / "run.json").read_text())
    field = json.loads((run / "field" / "report.json").read_text()) if (run / "field" / "report.json").is_file() else {}
    poses = json.loads((run / "poses.json").read_text())["objects"] if (run / "poses.json").is_file() else []
    within = sum(1 for o in poses if o.get("error") and o["error"]["translation_mm"] <= 5
                 and o["error"]["rotation_deg"] <= 5)
    gate = ""
    for line in (proc.stdout + proc.stderr).splitlines():
        if "gate" in line.lower():
            gate = line.strip()
            break
    print("| burners | state | exit | objects within 5 mm / 5° | field steps | stopped by | wall s | gate message |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    print(f"| {a.burners} | {meta.get('state')} | {proc.returncode} | {within}/{len(poses)} | {field.get('steps')} | "
          f"{field.get('stopped_by')} | {wall:.0f} | {gate or '-'} |")
    ok = (meta.get("state") == "done" and proc.returncode == 0 and within == len(poses) == 5) or \
         (meta.get("state") in ("failed", "fault") and proc.returncode == 1 and bool(gate))
    print("as promised" if ok else f"NOT as promised: see {run}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
