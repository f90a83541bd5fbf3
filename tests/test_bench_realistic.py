"""``fitngp bench realistic``: the scoring in canonical frames, poses in the file's frame, a smoke run."""

import json

import numpy as np
import pytest

from fitngp.fitting.catalogue import load_catalogue
from fitngp.sim import suite

CAT = suite.SUITE_DIR / "catalogue.yaml"


def test_poses_json_reports_the_file_frame(tmp_path):
    from fitngp.fitting.results import FitResult, write_poses_json

    cat = load_catalogue(CAT, n_points=200)
    m = cat.entries[cat.index("l_bracket_alu")].model
    T = np.eye(4)
    T[:3, 3] = [0.45, 0.01, 0.015]
    r = FitResult("l_bracket_alu_1", m.name, 0, T, 0.9, 0.1, m.symmetry)
    write_poses_json(tmp_path / "poses.json", [r], {m.name: m})
    o = json.loads((tmp_path / "poses.json").read_text())["objects"][0]
    assert np.allclose(o["base_T_obj"], T)
    assert np.allclose(np.asarray(o["base_T_file"]) @ m.file_T_model, T)


def _fake_run(root, scene, catalogue, shift_mm=0.0, extra=None):
    """A run folder whose poses are the truth (in canonical frames) moved by ``shift_mm``."""
    from fitngp.sim.scene import load_scene

    s = load_scene(suite.SUITE_DIR / "scenes" / f"{scene}.yaml")
    (root / "scan").mkdir(parents=True)
    (root / "scan" / "truth.json").write_text(json.dumps(s.as_truth(), default=lambda a: a.tolist()))
    models = {e.model.name: e.model for e in catalogue.entries}
    objs = []
    for o in s.objects:
        T = models[o.model].from_file_frame(o.base_T_obj)
        T[:3, 3] += [shift_mm / 1000, 0, 0]
        objs.append({"model": o.model, "base_T_obj": T.tolist()})
    objs += extra or []
    (root / "poses.json").write_text(json.dumps({"objects": objs}))
    return s


def test_score_realistic(tmp_path):
    from fitngp.bench.realistic import score_realistic

    cat = load_catalogue(CAT, n_points=200)
    s = _fake_run(tmp_path / "a", "r2_brackets_touching", cat, shift_mm=1.0)
    d = s.distractors[0].world_mesh().vertices.mean(axis=0)
    phantom = np.eye(4)
    phantom[:3, 3] = d
    nothing = np.eye(4)
    nothing[:3, 3] = [0.2, 0.3, 0.0]
    wrong = np.eye(4)
    wrong[:3, 3] = s.objects[0].world_mesh().vertices.mean(axis=0)
    other = "m3_nut" if s.objects[0].model != "m3_nut" else "m12_nut"
    r = score_realistic(tmp_path / "a", cat)
    assert r["found"] == r["objects"] == len(s.objects) and r["phantoms"] == 0
    assert all(abs(o["translation_mm"] - 1.0) < 1e-6 and o["rotation_deg"] < 1e-4 for o in r["per_object"])
    s = _fake_run(tmp_path / "b", "r2_brackets_touching", cat,
                  extra=[{"model": "m3_nut", "base_T_obj": phantom.tolist()},
                         {"model": "m3_nut", "base_T_obj": nothing.tolist()},
                         {"model": other, "base_T_obj": wrong.tolist()}])
    r = score_realistic(tmp_path / "b", cat)
    assert (r["wrong_model"], r["phantoms_on_distractors"], r["phantoms_empty"]) == (1, 1, 1)


@pytest.mark.slow
def test_smoke_run_end_to_end(tmp_path):
    from fitngp.bench.realistic import REALISTIC_CONFIG, SMOKE, run_realistic
    from fitngp.config import load_config, with_overrides

    config = with_overrides(load_config(REALISTIC_CONFIG), cell={"runs_dir": str(tmp_path / "runs")})
    md = run_realistic(config, tmp_path / "out", SMOKE, log=lambda *a: None)
    doc = json.loads(md.with_suffix(".json").read_text())
    (case,) = doc["cases"]
    assert case["objects"] == 7 and case["camera_error_rms_mm"] > 0.3
    assert (tmp_path / "out" / "realistic_smoke.png").is_file()
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["realistic_smoke.json", "realistic_smoke.md",
                                                                      "realistic_smoke.png"]


def test_the_fit_stage_scores_file_frame_truth_in_canonical_frames(tmp_path):
    from fitngp.fitting.results import FitResult, load_truth
    from fitngp.fitting.workflow import score

    cat = load_catalogue(CAT, n_points=200)
    s = _fake_run(tmp_path / "a", "r1_fasteners", cat, shift_mm=0.5)
    models = {e.model.name: e.model for e in cat.entries}
    poses = json.loads((tmp_path / "a" / "poses.json").read_text())["objects"]
    results = [FitResult(f"{o['model']}_{i}", o["model"], cat.index(o["model"]), np.asarray(o["base_T_obj"]), 0.9,
                         0.1, models[o["model"]].symmetry) for i, o in enumerate(poses)]
    report: dict = {}
    score(results, load_truth(tmp_path / "a" / "scan" / "truth.json")[0], report, models)
    assert report["truth"]["found"] == len(s.objects)
    assert all(abs(r.error["translation_mm"] - 0.5) < 1e-6 and r.error["rotation_deg"] < 1e-3 for r in results)
