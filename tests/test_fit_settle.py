"""Parts rest on the table (fitting/settle.py): a fitted pose that floats, sinks or tilts off its
resting pose is put back on the table; its spin stays as fitted, and a part that leans on
another, rests on something else, or stands far off any resting pose is left alone."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from fitngp.fitting.catalogue import load_catalogue
from fitngp.fitting.config import FitConfig
from fitngp.fitting.ideal import IdealDensity
from fitngp.fitting.optimise import fit_objects
from fitngp.fitting.proposals import Proposal
from fitngp.fitting.results import FitResult
from fitngp.fitting.settle import settle_pose, settle_results
from fitngp.geometry import make_T

torch.set_num_threads(1)  # see test_fit_core.py
ROOT = Path(__file__).resolve().parents[1]


def _rot(axis, deg: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    t = np.radians(deg)
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


@pytest.fixture(scope="module")
def models():
    return {m.name: m for m in load_catalogue(ROOT / "config" / "objects" / "m8.yaml").models}


def _resting(model, k: int, xy=(0.45, 0.0), yaw_deg: float = 23.0) -> np.ndarray:
    """The model in its k-th most likely resting pose on z = 0, turned about the vertical."""
    poses, _ = trimesh.poses.compute_stable_poses(model.mesh, n_samples=1, threshold=0.0)
    T = make_T(_rot([0, 0, 1], yaw_deg), [xy[0], xy[1], 0.0]) @ poses[k]
    return T


def _tilt_axis(T) -> np.ndarray:
    """A horizontal axis normal to the part's symmetry axis: a turn about it tilts the axis (a turn
    about the axis itself is a spin, which settling leaves alone)."""
    a = np.cross([0.0, 0.0, 1.0], T[:3, 2])
    return a if np.linalg.norm(a) > 1e-6 else np.array([0.3, 1.0, 0.0])


def _errors(model, T, T_true) -> tuple[float, float]:
    return (float(np.linalg.norm(T[:3, 3] - T_true[:3, 3]) * 1000),
            float(model.symmetry.rotation_error_deg(T[:3, :3], T_true[:3, :3])))


def _result(model, index: int, T, name: str) -> FitResult:
    return FitResult(name=name, model=model.name, model_index=index, base_T_obj=T.copy(), fitness=0.8, margin=0.1,
                     symmetry=model.symmetry)


@pytest.mark.parametrize("name,k", [("m8_nut", 0), ("m8x25_hex_bolt", 0), ("m8x25_socket_screw", 1)])
def test_a_part_fitted_tilted_and_floating_is_put_back_on_the_table(models, name, k):
    """The pose the field gave (its axis tilted 8°, 0.9 mm off the table) comes back to the
    resting truth within 0.05 mm / 0.05°."""
    m = models[name]
    T_true = _resting(m, k)
    T = T_true.copy()
    T[:3, :3] = _rot(_tilt_axis(T_true), 8.0) @ T[:3, :3]
    T[2, 3] += 0.0009
    assert _errors(m, T, T_true)[1] > 7.0
    got = settle_pose(m, T, 0.0, 15.0, 0.003)
    assert got is not None
    t_mm, r_deg = _errors(m, got[0], T_true)
    assert t_mm < 0.05 and r_deg < 0.05, (t_mm, r_deg)


def test_settling_keeps_the_spin_the_fit_read(models):
    """A lying bolt spun 4° about its axis: the settled pose keeps those 4° (the spin is the field's
    and the views' to read; the hull's facets would snap it) and fixes the tilt and the height."""
    m = models["m8x25_hex_bolt"]
    T_true = _resting(m, 0)
    spun = T_true.copy()
    spun[:3, :3] = spun[:3, :3] @ _rot([0, 0, 1], 4.0)
    T = spun.copy()
    T[:3, :3] = _rot(_tilt_axis(T_true), 6.0) @ T[:3, :3]
    T[2, 3] -= 0.0006
    out, tilt, lift = settle_pose(m, T, 0.0, 15.0, 0.003)
    assert 3.0 < tilt < 9.0 and lift > 0
    assert _errors(m, out, spun)[1] < 0.3
    assert abs(_errors(m, out, T_true)[1] - 4.0) < 0.3


def test_a_part_that_leans_on_another_or_rests_on_something_else_is_left(models):
    nut, bolt = models["m8_nut"], models["m8x25_hex_bolt"]
    idx = {n: i for i, n in enumerate(models)}
    mlist = list(models.values())
    cfg = FitConfig()
    # a nut 6 mm above the table (on a box the catalogue does not hold)
    high = _resting(nut, 0)
    high[2, 3] += 0.006
    # a bolt whose head lies against a nut (under a millimetre apart), both 1 mm high
    n2 = _resting(nut, 0, xy=(0.30, 0.0))
    n2[2, 3] += 0.001
    b2 = _resting(bolt, 0, xy=(0.30 + 0.0112, 0.0), yaw_deg=0.0)
    b2[2, 3] += 0.001
    # a nut standing 40° off any resting pose, touching the table
    lean = _resting(nut, 0, xy=(0.60, 0.0))
    lean[:3, :3] = _rot([1, 0, 0], 40.0) @ lean[:3, :3]
    V = nut.mesh.vertices @ lean[:3, :3].T + lean[:3, 3]
    lean[2, 3] -= V[:, 2].min()
    rs = [_result(nut, idx["m8_nut"], high, "high"), _result(nut, idx["m8_nut"], n2, "n2"),
          _result(bolt, idx["m8x25_hex_bolt"], b2, "b2"), _result(nut, idx["m8_nut"], lean, "lean")]
    before = [r.base_T_obj.copy() for r in rs]
    gaps = {}
    for r in rs[1:3]:
        other = rs[2] if r is rs[1] else rs[1]
        P = mlist[r.model_index].points @ r.base_T_obj[:3, :3].T + r.base_T_obj[:3, 3]
        Q = mlist[other.model_index].points @ other.base_T_obj[:3, :3].T + other.base_T_obj[:3, 3]
        gaps[r.name] = float(np.min(np.linalg.norm(P[:, None] - Q[None], axis=2)))
    assert all(g < cfg.settle_gap_m for g in gaps.values()), gaps
    report = settle_results(rs, mlist, 0.0, cfg)
    for r, T0 in zip(rs, before):
        assert np.array_equal(r.base_T_obj, T0), r.name
        assert "settled" not in r.extra and "left" in report[r.name]
    assert "touches" in report["n2"]["left"] and "touches" in report["b2"]["left"]


def test_the_fit_settles_a_nut_its_field_shows_floating(models):
    """Through the whole fit stage: the density holds a nut 0.8 mm above the table and 5° off flat
    (a trained field's bias under a part). The fit finds it there; settling (the default) puts it
    on the table, within 0.1 mm / 0.1° of its resting truth; with settling off it stays off."""
    nut = models["m8_nut"]
    T_true = _resting(nut, 0)
    T_field = T_true.copy()
    T_field[:3, :3] = _rot([1.0, 0.5, 0.0], 5.0) @ T_field[:3, :3]
    T_field[2, 3] += 0.0008
    ideal = IdealDensity([nut.mesh], [T_field], table_z=0.0)
    prop = Proposal(centre=T_field[:3, 3] + [0.0004, -0.0003, 0.0], extent=np.array([0.016, 0.016, 0.008]),
                    volume_mm3=nut.volume_mm3)
    cfg = replace(FitConfig(), min_coverage=0.0)
    report: dict = {}
    on = fit_objects(ideal, [nut], [prop], cfg, table_z=0.0, report=report)
    assert len(on) == 1
    t_mm, r_deg = _errors(nut, on[0].base_T_obj, T_true)
    assert t_mm < 0.1 and r_deg < 0.1, (t_mm, r_deg)
    assert report["settled"][on[0].name]["lift_mm"] < -0.5 and on[0].extra["settled"]["tilt_deg"] > 3.0
    off = fit_objects(ideal, [nut], [prop], replace(cfg, settle_tilt_deg=0.0), table_z=0.0)
    assert _errors(nut, off[0].base_T_obj, T_true)[1] > 3.0
