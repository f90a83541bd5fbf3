"""`fitngp bench paper` machinery on a seconds-sized protocol: every table, plot and the raw JSON
are written, and a rerun resumes from the stored cases instead of recomputing them."""

import json

import pytest

from fitngp.cli import main


@pytest.mark.slow
def test_bench_paper_smoke_writes_every_table_and_plot_and_resumes(tmp_path, capsys):
    out = tmp_path / "bench"
    assert main(["bench", "paper", "--smoke", "--out", str(out)]) == 0
    md = (out / "paper.md").read_text()
    for heading in ("Main result and ablations", "Per scene", "Views curve", "Coverage curve", "Curve points by seed"):
        assert heading in md
    for row in ("without camera pose refinement", "without normal samples", "1.60", "17.30", "43.20"):
        assert row in md
    assert (out / "paper_views.png").stat().st_size > 1000
    assert (out / "paper_coverage.png").stat().st_size > 1000
    raw = json.loads((out / "paper.json").read_text())
    assert {"stamp", "summary", "cases", "curves"} <= set(raw)
    assert raw["stamp"]["cores"] >= 1 and raw["stamp"]["commit"]
    cases = sorted(p.name for p in (out / "cases").glob("*.json"))
    # coverage 180° keeps every view: that point is the "all" case, not a second run of it
    assert "default-all.json" in cases and "default-no_refine.json" in cases and len(cases) == 6
    assert raw["curves"]["coverage"]["180.0"][0]["key"] == "default-all"
    # every case scored against the truth of the 5 objects of the default scene
    assert all(json.loads((out / "cases" / c).read_text())["objects"] == 5 for c in cases)
    # the field's budget is wall-clock time: each case records how far its field got in it (the
    # smoke budget is a few seconds, so a slow machine may get no step at all: recorded as 0)
    assert all(isinstance(json.loads((out / "cases" / c).read_text())["field_steps"], int) for c in cases)
    assert "Field steps in the budget: median" in md and "Cases run on: " in md
    capsys.readouterr()
    stamps = {c: (out / "cases" / c).stat().st_mtime_ns for c in cases}
    assert main(["bench", "paper", "--smoke", "--out", str(out)]) == 0
    assert "already done (resumed)" in capsys.readouterr().out
    assert {c: (out / "cases" / c).stat().st_mtime_ns for c in cases} == stamps

    # --refit: every case is proposed and fitted again on its stored field, which is not retrained
    fields = {p: p.stat().st_mtime_ns for p in (out / "work").glob("*/field/field.pt")}
    assert len(fields) == 6
    assert main(["bench", "paper", "--smoke", "--refit", "--out", str(out)]) == 0
    assert {p: p.stat().st_mtime_ns for p in fields} == fields
    refit = {c: json.loads((out / "cases" / c).read_text()) for c in cases}
    assert all(r.get("refit_commit") for r in refit.values())
    assert all((out / "cases" / c).stat().st_mtime_ns != stamps[c] for c in cases)
    # a second refit at the same commit has nothing left to do
    capsys.readouterr()
    assert main(["bench", "paper", "--smoke", "--refit", "--out", str(out)]) == 0
    assert capsys.readouterr().out.count("already done (resumed)") == 6


@pytest.mark.slow
def test_bench_paper_runs_cases_in_parallel_workers_and_reports_a_partial_run(tmp_path, capsys):
    out = tmp_path / "bench"
    assert main(["bench", "paper", "--smoke", "--jobs", "2", "--out", str(out)]) == 0
    log = capsys.readouterr().out
    cases = sorted(p.name for p in (out / "cases").glob("*.json"))
    assert len(cases) == 6 and "6 of 6 cases done" in (out / "paper.md").read_text()
    # the case without normal samples fits the "all" case's field: it starts only once that is done
    assert log.index("default-all: done") < log.index("default-no_normals: started")
    results = {c: json.loads((out / "cases" / c).read_text()) for c in cases}
    assert all(r["objects"] == 5 and r["wall_s"] > 0 and r["commit"] for r in results.values())
    # a partial store: the report is written from what is done, names what is missing, runs nothing
    (out / "cases" / "default-views8-s0.json").unlink()
    stamps = {p: p.stat().st_mtime_ns for p in (out / "cases").glob("*.json")}
    assert main(["bench", "paper", "--smoke", "--report", "--out", str(out)]) == 0
    md = (out / "paper.md").read_text()
    assert "5 of 6 cases done; 1 not run yet" in md
    assert json.loads((out / "paper.json").read_text())["missing"] == ["default-views8-s0"]
    assert {p: p.stat().st_mtime_ns for p in (out / "cases").glob("*.json")} == stamps
    assert not (out / "cases" / "default-views8-s0.json").exists()
    # a refit stopped part way leaves the case's folder aside with its field: the next refit uses it
    work = out / "work"
    field_mtime = (work / "default-no_refine" / "field" / "field.pt").stat().st_mtime_ns
    (work / "default-no_refine").rename(work / "default-no_refine.refit")
    (work / "default-no_refine" / "scan").mkdir(parents=True)
    assert main(["bench", "paper", "--smoke", "--refit", "--jobs", "2", "--out", str(out)]) == 0
    assert (work / "default-no_refine" / "field" / "field.pt").stat().st_mtime_ns == field_mtime
    assert not (work / "default-no_refine.refit").exists()
    assert json.loads((out / "cases" / "default-no_refine.json").read_text())["refit_commit"]
    assert main(["bench", "paper", "--smoke", "--jobs", "0", "--out", str(out)]) == 2
    assert "--jobs 0" in capsys.readouterr().err


def test_speed_line_flags_cases_whose_field_got_far_fewer_steps():
    from fitngp.bench.paper import _speed_line

    fast = [{"field_steps": n} for n in (500, 480, 520, 510)]
    assert "median 505, 480–520 over the 4 case(s)" in _speed_line(fast)
    assert "under 60%" not in _speed_line(fast)
    slow = _speed_line(fast + [{"field_steps": 162}, {"field_steps": None}])
    assert "over the 5 case(s)" in slow and "1 got under 60% of the median" in slow
    assert _speed_line([{"field_s": 180}]) == ""     # cases stored before steps were recorded
    mixed = _speed_line([{"cpu": "Intel Xeon"}, {"cpu": "AMD EPYC"}, {"cpu": "AMD EPYC"}, {}])
    assert mixed == "\n\nCases run on: AMD EPYC (2), Intel Xeon (1), 1 not recorded."


def test_curve_points_are_split_by_seed_pooled_over_scenes():
    from fitngp.bench.paper import _by_seed

    def case(key: str, err: float, found: int = 2) -> dict:
        return {"key": key, "pair_translation_mm": [err] * found, "pair_rotation_deg": [1.0] * found,
                "abs_translation_mm": [err] * found, "abs_rotation_deg": [1.0] * found, "objects": 2, "found": found}

    assert _by_seed({"views": {78: [case("m8_1-all", 1.0)]}}) is None   # only "all" cases: no seed
    curves = {"views": {10: [case("m8_1-views10-s0", 1.0), case("m8_2-views10-s0", 3.0),
                             case("m8_1-views10-s4", 2.5, found=0)],
                        78: [case("m8_1-all", 9.0)]},
              "coverage": {30.0: [case("m8_1-cov30-s4", 4.0, found=1)], 180.0: [case("m8_1-all", 9.0)]}}
    table = _by_seed(curves)
    assert "| seed | 10 views | 30° |" in table          # the "all"-only points are left out
    assert "| 0 | 4/4 · 2.00 | - |" in table             # pooled over both scenes; seed 0 ran no 30°
    assert "| 4 | 0/2 · - | 1/2 · 4.00 |" in table       # nothing found: no median to show
    assert "9.00" not in table                            # the "all" case belongs to no seed


def test_curve_points_are_split_by_machine_only_where_machines_mix():
    from fitngp.bench.paper import _by_machine

    def case(err: float, cpu: str | None = None, steps: int | None = None) -> dict:
        c = {"pair_translation_mm": [err, err], "pair_rotation_deg": [1.0, 1.0], "abs_translation_mm": [err],
             "abs_rotation_deg": [1.0], "objects": 2, "found": 2, "field_steps": steps}
        return c if cpu is None else {**c, "cpu": cpu}

    one = {"views": {10: [case(1.0, "AMD EPYC", 400), case(1.2, "AMD EPYC", 420)]}}
    assert _by_machine(one) is None                       # one machine: nothing to split
    mixed = {"views": {10: [case(1.0), case(1.1), case(2.0, "AMD EPYC", 400)], 20: [case(1.0)]},
             "coverage": {30.0: [case(3.0, "AMD EPYC", 380)]}}
    table = _by_machine(mixed)
    lines = [ln for ln in table.splitlines() if ln.startswith("| 10 views")]
    assert len(lines) == 2                                # the mixed point, one row per machine
    assert "| 10 views | AMD EPYC | 1 | 2/2 | 2.00 |" in table and "| 400 |" in table
    assert "| 10 views | not recorded | 2 | 4/4 |" in table
    assert "20 views" not in table and "30°" not in table  # points from one machine only are left out


def test_curve_subsets_are_the_protocols_draws_and_respect_their_angle():
    import numpy as np

    from fitngp.bench.paper import coverage_reference, coverage_views, random_views

    views = list(range(78))
    # the draw the stored runs used (m8_1-views10-s4's scan holds these views): a change here
    # would make the cases still to run a different protocol from the ones stored
    assert random_views(views, 10, 4) == [2, 8, 10, 13, 18, 29, 34, 54, 55, 61]
    assert random_views(views, 10, 4) != random_views(views, 10, 5)
    assert len(set(random_views(views, 40, 0))) == 40
    rng = np.random.default_rng(0)
    d = rng.normal(size=(78, 3))
    d[:, 2] = np.abs(d[:, 2])                              # a hemisphere of camera directions
    dirs = {v: d[v] / np.linalg.norm(d[v]) for v in views}
    ref = dirs[coverage_reference(views, 4)]
    keep = coverage_views(views, dirs, 30.0, 4)
    assert coverage_reference(views, 4) in keep
    angle = {v: np.degrees(np.arccos(np.clip(dirs[v] @ ref, -1, 1))) for v in views}
    assert all(angle[v] <= 30 for v in keep) and all(angle[v] > 30 for v in set(views) - set(keep))
    assert coverage_views(views, dirs, 180.0, 4) == views
