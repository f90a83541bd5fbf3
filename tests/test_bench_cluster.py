"""``fitngp bench paper --ray``: the cases as Ray tasks. On a local Ray, a step-budgeted protocol
gives the same cases, poses and tables as ``--jobs 1`` (bit for bit: same scan, same seeds, one
torch thread each), and a rerun resumes from the store without starting Ray."""

import json
import shutil
import sys
from pathlib import Path

import pytest

from fitngp.cli import main

TINY = str(Path(__file__).resolve().parent / "data" / "speed_tiny.yaml")
TIMES = {"seconds", "wall_s", "field_s", "field_rays_per_s", "fit_s"}   # what a case measures of its machine


def _table(md: str, heading: str) -> str:
    return md.split(f"## {heading}", 1)[1].split("\n## ", 1)[0]


@pytest.mark.slow
def test_ray_local_runs_the_cases_and_matches_jobs_1(tmp_path, capsys):
    import torch

    threads = torch.get_num_threads()   # --jobs 1 runs the cases here, with the config's one thread
    try:
        _ray_matches_jobs_1(tmp_path, capsys)
    finally:
        torch.set_num_threads(threads)


def _ray_matches_jobs_1(tmp_path, capsys):
    # three cases: "all", "no_refine", and "no_normals" on the "all" case's field (it waits for it)
    args = ["bench", "paper", "--smoke", "--no-curves", "--steps", "40", "--budget", "1200", "--config", TINY]
    one, ray = tmp_path / "jobs1", tmp_path / "ray"
    assert main([*args, "--jobs", "1", "--out", str(one)]) == 0
    shutil.copytree(one / "work" / "scan_default", ray / "work" / "scan_default")   # the same scan for both
    capsys.readouterr()
    assert main([*args, "--ray", "local", "--out", str(ray)]) == 0
    log = capsys.readouterr().out
    assert "3 case(s) to run of 3, as tasks on Ray (local)" in log and "1 per case" in log
    assert log.index("default-all: done") < log.index("default-no_normals: submitted")
    keys = sorted(p.name for p in (one / "cases").glob("*.json"))
    assert keys == sorted(p.name for p in (ray / "cases").glob("*.json")) and len(keys) == 3
    for k in keys:
        a, b = (json.loads((d / "cases" / k).read_text()) for d in (one, ray))
        assert a["field_steps"] == 40 and a["objects"] == 5
        assert {x: v for x, v in a.items() if x not in TIMES} == {x: v for x, v in b.items() if x not in TIMES}, k
        run = k.removesuffix(".json")
        assert (one / "work" / run / "poses.json").read_text() == (ray / "work" / run / "poses.json").read_text()
    assert any(json.loads((one / "work" / k.removesuffix(".json") / "poses.json").read_text())["objects"]
               for k in keys)   # some case fitted something, so poses were compared, not two empty lists
    md_one, md_ray = ((d / "paper.md").read_text() for d in (one, ray))
    main_heading = "Main result and ablations (median relative error over all object pairs)"
    assert _table(md_one, main_heading) == _table(md_ray, main_heading)
    # per scene: every column but the field's and the fit's seconds
    rows = [[r.split("|")[1:-3] for r in _table(md, "Per scene (all)").splitlines() if r.startswith("| default")]
            for md in (md_one, md_ray)]
    assert rows[0] == rows[1] and rows[0]

    # rerun: everything is stored, so nothing is submitted and Ray is not started
    assert main([*args, "--ray", "local", "--out", str(ray)]) == 0
    log = capsys.readouterr().out
    assert log.count("already done (resumed)") == 3 and "Ray at" not in log


def test_ray_flags_are_checked_and_a_missing_ray_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    from fitngp.bench.cluster import connect
    from fitngp.bench.paper import case_cpus
    from fitngp.config import load_config
    from fitngp.errors import InputError

    assert main(["bench", "paper", "--smoke", "--jobs", "2", "--ray", "local", "--out", str(tmp_path)]) == 2
    assert "--jobs and --ray: choose one" in capsys.readouterr().err
    assert main(["bench", "paper", "--smoke", "--steps", "0", "--out", str(tmp_path)]) == 2
    assert "--steps 0: pass a number of field steps ≥ 1" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(InputError, match=r'pip install -e ".\[cluster\]"'):
        connect("local")
    # a case's CPU share on a cluster: field.threads, 1 where it is 0 (all cores)
    from fitngp.options import with_overrides

    assert case_cpus(load_config(TINY)) == 1
    assert case_cpus(load_config(None)) == 1
    assert case_cpus(with_overrides(load_config(None), field={"threads": 4})) == 4


@pytest.mark.slow
def test_realistic_on_a_local_ray_equals_the_same_case_run_here(tmp_path):
    from dataclasses import replace

    import torch

    from fitngp.bench.realistic import REALISTIC_CONFIG, SMOKE, run_realistic
    from fitngp.config import load_config, with_overrides

    config = with_overrides(load_config(REALISTIC_CONFIG), cell={"runs_dir": str(tmp_path / "runs")},
                            field={"threads": 1})
    # a cap far above the time the steps take: the field's schedules (resolution, poses, local
    # fields) follow the larger of the step and the time fraction, so a tight cap (SMOKE's 60 s on a
    # busy machine) makes a case depend on the clock even when the steps end it
    suite = replace(SMOKE, cap_s=1200.0)
    threads = torch.get_num_threads()
    try:
        here = run_realistic(config, tmp_path / "here", suite, work=tmp_path / "w1", log=lambda *a: None)
    finally:
        torch.set_num_threads(threads)
    shutil.copytree(tmp_path / "w1" / "scans", tmp_path / "w2" / "scans")   # the same renders
    on_ray = run_realistic(config, tmp_path / "ray", suite, work=tmp_path / "w2", log=lambda *a: None, ray="local")
    (a,) = json.loads(here.with_suffix(".json").read_text())["cases"]
    (b,) = json.loads(on_ray.with_suffix(".json").read_text())["cases"]
    assert a["objects"] == 7 and a["field_steps"] == SMOKE.steps
    assert {k: v for k, v in a.items() if k not in ("seconds", "wall_s", "rays_per_s")} == \
        {k: v for k, v in b.items() if k not in ("seconds", "wall_s", "rays_per_s")}
