"""Acceptance against the ideal density of a sim-M8 scene: every object found, right model, no phantoms.

The control: the density of the true meshes at their true poses (fitting/ideal.py), proposals
from that density (detector-free), every catalogue model tried on every cluster, one batch.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fitngp.fitting.catalogue import load_catalogue
from fitngp.fitting.config import FitConfig
from fitngp.fitting.fitness import beta_length
from fitngp.fitting.ideal import IdealDensity
from fitngp.fitting.metrics import match_to_truth, relative_errors
from fitngp.fitting.optimise import fit_objects
from fitngp.fitting.proposals import propose_from_density
from fitngp.fitting.symmetry import parse_symmetry

torch.set_num_threads(1)  # see test_fit_core.py
ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow  # a whole scene: rendered, baked, fitted (a minute and more on 2 cores)


@pytest.fixture(scope="module")
def fitted():
    from fitngp.sim.scene import load_scene

    scene = load_scene("m8_1")
    cat = load_catalogue(ROOT / "config" / "objects" / "m8.yaml")
    ideal = IdealDensity([o.mesh for o in scene.objects], [o.base_T_obj for o in scene.objects])
    cfg = FitConfig()
    c = np.array([scene.centre[0], scene.centre[1], scene.table_z])
    props, specks = propose_from_density(ideal, c + [-0.1, -0.1, -0.01], c + [0.1, 0.1, 0.06], scene.table_z,
                                         voxel=cfg.proposal_voxel_m, beta_len=beta_length(cfg))
    report: dict = {}
    results = fit_objects(ideal, cat, props, cfg, table_z=scene.table_z, report=report)
    return scene, props, specks, results, report


def test_one_cluster_per_object(fitted):
    scene, props, specks, _, _ = fitted
    assert len(props) == len(scene.objects) and not specks
    for o in scene.objects:
        d = min(np.linalg.norm(p.centre - o.base_T_obj[:3, 3]) for p in props)
        assert d < 0.004


def test_every_object_found_with_the_right_model_and_no_phantoms(fitted):
    scene, _, _, results, report = fitted
    assert len(results) == len(scene.objects)
    assert report["unexplained"] == []
    pairs = match_to_truth([(r.model, r.base_T_obj) for r in results],
                           [(o.model, o.base_T_obj) for o in scene.objects])
    assert all(e is not None for _, e in pairs)
    T_est, T_true, syms = [], [], []
    for ti, ei in pairs:
        o, r = scene.objects[ti], results[ei]
        sym = parse_symmetry(o.symmetry)
        t_mm = np.linalg.norm(r.base_T_obj[:3, 3] - o.base_T_obj[:3, 3]) * 1000
        assert t_mm < 0.3, (o.name, t_mm)
        # the socket screw's spin is seen only through its 6 mm hex socket: refined apart, on
        # the spin-sensitive surface (fitting/spin.py); the whole-model fitness is flat in it
        deg = sym.rotation_error_deg(r.base_T_obj[:3, :3], o.base_T_obj[:3, :3])
        assert deg < 1.5, (o.name, deg)
        assert r.spin_observable is True and r.to_json()["spin_observable"] is True
        assert r.fitness > 0.8
        T_est.append(r.base_T_obj)
        T_true.append(o.base_T_obj)
        syms.append(sym)
    pm, pd = relative_errors(T_est, T_true, syms)
    # relative translations carry the rotation error times the distance between parts (~60 mm)
    assert np.median(pm) < 1.5 and np.median(pd) < 2.0, (np.median(pm), np.median(pd))


def test_margins_separate_the_bolt_lengths(fitted):
    """Every hex bolt beats the best other model at its place by > 0.02, so every other bolt length
    there is at least that far behind. Which model comes second depends on the hypothesis set (with
    each model's starts thinned by its symmetry, a socket screw of the same length can rank above a
    bolt of another length); the margin is what separates."""
    _, _, _, results, _ = fitted
    for r in results:
        if "hex_bolt" in r.model:
            assert r.runner_up and r.runner_up != r.model and r.margin > 0.02, (r.name, r.runner_up, r.margin)
