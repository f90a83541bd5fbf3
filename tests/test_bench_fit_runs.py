"""``fitngp bench fit --runs``: the fit again on finished run folders, stage by stage."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fitngp.bench.fit_runs import STAGE_KEYS, fit_runs_table
from fitngp.cli import main

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "tests" / "data" / "speed_tiny.yaml"


def _report(run: str, n: int, secs: dict, errs: list, pairs: list) -> dict:
    per = [{"truth": f"o{i}", "found": f"r{i}", "translation_mm": a, "rotation_deg": b}
           for i, (a, b) in enumerate(errs)]
    return {"run": run, "scene": "default", "objects_fitted": n, "seconds": secs,
            "truth": {"objects": len(errs), "found": len(errs), "wrong_model": 0, "phantoms": 1, "per_object": per,
                      "pairs_mm": [p[0] for p in pairs], "pairs_deg": [p[1] for p in pairs]}}


def test_the_table_splits_every_stage_per_object_and_pools_the_runs():
    a = _report("runs/a", 2, dict(bake=1.0, optimise=4.0, polish=2.0, spin=1.0, spin_views=2.0, total=10.0),
                [(1.0, 2.0), (3.0, 4.0)], [(1.0, 1.0)])
    b = _report("runs/b", 3, dict(bake=3.0, optimise=2.0, polish=1.0, spin=2.0, spin_views=4.0, total=12.0),
                [(0.5, 0.5), (2.0, 1.0), (5.0, 3.0)], [(2.0, 2.0), (3.0, 3.0), (4.0, 4.0)])
    md = fit_runs_table([a, b])
    lines = md.splitlines()
    head = lines[0]
    for name in ("bake s", "optimise s", "polish s", "clutter s", "spin (field) s", "spin (views) s", "s/object"):
        assert name in head
    assert len(STAGE_KEYS) == 6   # a report without a stage's key (an older run's: no clutter) counts it 0
    row_a = lines[2]
    assert "4.0 (2.00)" in row_a and "| 10.0 | 5.00 |" in row_a and "2/2, 1 phantoms" in row_a
    pooled = lines[4]
    # bake 1 + 3 over 5 objects; total 22 s over 5; medians over all 5 objects and all 4 pairs
    assert pooled.startswith("| all | 5 | 4.0 (0.80)") and "| 22.0 | 4.40 |" in pooled
    assert "5/5, 2 phantoms" in pooled and "2.00 / 2.00" in pooled and "2.50 / 2.50" in pooled


def test_runs_that_are_not_finished_run_folders_are_refused(tmp_path, capsys):
    assert main(["bench", "fit", "--runs", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "no such folder" in capsys.readouterr().err
    (tmp_path / "half").mkdir()
    assert main(["bench", "fit", "--runs", str(tmp_path / "half"), "--out", str(tmp_path / "o")]) == 2
    assert "no field/field.pt" in capsys.readouterr().err


@pytest.mark.slow
def test_a_refit_on_a_finished_run_finds_what_its_fit_stage_found(tmp_path):
    """The tiny cell's job (12 views, a 60-step field) through ``fitngp bench speed``, then its
    run folder fitted again: the same objects at the same poses, and every stage timed."""
    assert main(["bench", "speed", "--config", str(TINY), "--device", "cpu", "--out", str(tmp_path / "speed")]) == 0
    run = tmp_path / "speed" / "work" / "cpu"
    assert main(["bench", "fit", "--config", str(TINY), "--runs", str(run), "--threads", "1",
                 "--out", str(tmp_path / "fit")]) == 0
    raw = json.loads((tmp_path / "fit" / "fit_runs.json").read_text())
    (rep,) = raw["runs"]
    assert set(STAGE_KEYS) <= set(rep["seconds"]) and rep["seconds"]["total"] > 0
    before = json.loads((run / "poses.json").read_text())["objects"]
    after = rep["truth"]["per_object"]
    assert rep["objects_fitted"] == len(before)
    stage = json.loads((run / "fit_report.json").read_text())["truth"]
    assert rep["truth"]["found"] == stage["found"] and rep["truth"]["wrong_model"] == stage["wrong_model"]
    for o, p in zip(stage["per_object"], after):
        assert o.get("found") == p.get("found")
        if o.get("found"):
            assert abs(o["translation_mm"] - p["translation_mm"]) < 0.05
            assert abs(o["rotation_deg"] - p["rotation_deg"]) < 0.5
    assert "| default (cpu) |" in (tmp_path / "fit" / "fit_runs.md").read_text()
