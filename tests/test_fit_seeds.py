"""Parts that touch are one density cluster: the fit also starts at the k-means centres of the
cluster's matter (proposals.cluster_seeds, optimise.seeds_for), and a model is pruned only by the
models at least as large as itself that fit better at the same start (optimise._beaten_by_larger)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fitngp.fitting.config import FitConfig
from fitngp.fitting.proposals import Proposal, cluster_seeds


def test_the_seeds_spread_over_a_cluster_of_two_touching_blobs():
    rng = np.random.default_rng(1)
    big = rng.uniform([-0.02, -0.02, 0.0], [0.02, 0.02, 0.01], size=(4000, 3))
    small = rng.uniform([0.02, -0.004, 0.0], [0.03, 0.004, 0.008], size=(400, 3))
    both = np.concatenate([big, small])
    S = cluster_seeds(both, 4)
    assert S.shape == (9, 3)                                     # k = 2, 3 and 4
    # k-means halves the mass (two starts ~1 cm either side of the big blob's centre, where its
    # own centre is 0.5 cm off); the small blob, a tenth of the mass, gets a start within 1 cm
    assert np.linalg.norm(S - [0.0, 0.0, 0.005], axis=1).min() < 0.01
    assert np.linalg.norm(S - [0.025, 0.0, 0.004], axis=1).min() < 0.01
    assert np.array_equal(S, cluster_seeds(both, 4))             # deterministic
    assert cluster_seeds(big[:3], 3).shape == (0, 3)             # too few points: none


def test_a_model_smaller_than_its_cluster_starts_at_the_seeds_that_are_far_apart():
    from fitngp.fitting.optimise import seeds_for

    class M:
        diameter = 0.02

    cfg = FitConfig(cluster_seeds=4)
    starts = np.array([[0.0, 0, 0], [0.001, 0, 0], [0.03, 0, 0], [0.031, 0, 0], [-0.02, 0, 0]])
    assert seeds_for(M, starts, np.array([0.06, 0.03, 0.02]), cfg) == [0, 2, 4]   # 1 and 3: within 5 mm
    assert seeds_for(M, starts, np.array([0.02, 0.01, 0.01]), cfg) == [0]          # the cluster is its size
    assert seeds_for(M, starts, np.array([0.1, 0.06, 0.04]), cfg) == [0]           # a nut on a big part's face
    assert seeds_for(M, starts, np.array([0.06, 0.03, 0.02]), replace(cfg, cluster_seeds=0)) == [0]


def test_a_small_model_that_fits_one_face_does_not_prune_the_big_part():
    from fitngp.fitting.optimise import _beaten_by_larger

    # per row: group, site, model volume; the groups' best fitness by group id
    group = np.array([0, 0, 1, 1, 2, 3])
    site = np.array([0, 0, 0, 0, 0, 1])
    volume = np.array([5500.0, 5500, 450, 450, 50, 50])       # bracket, washer, nut at site 0; a nut at site 1
    best = np.array([0.55, 0.91, 0.2, 0.9])
    beaten = _beaten_by_larger(best, group, site, volume, gap=0.3)
    # the washer's 0.91 on a face says nothing against the bracket; the nut trails the washer (larger) by 0.71
    assert beaten.tolist() == [False, False, True, False]
    best[0] = 0.95    # a bracket that fits better than a nut by more than the gap prunes it
    assert _beaten_by_larger(best, group, site, volume, gap=0.3).tolist() == [False, False, True, False]
    best[2] = 0.7     # within the gap of every larger model: kept
    assert not _beaten_by_larger(best, group, site, volume, gap=0.3)[2]


def _bracket_and_bolt(bolt_x: float, sample_seed: int | None = None):
    """The realistic catalogue's models by name, and the poses of its L bracket resting on the table
    at x = 0.45 m and of the M6 bolt lying on its side at ``bolt_x``, touching it, not in it."""
    from scipy.spatial.transform import Rotation

    from fitngp.fitting.catalogue import load_catalogue
    from fitngp.geometry import make_T
    from fitngp.resources import config_dir

    by = {m.name: m for m in load_catalogue(config_dir() / "realistic" / "catalogue.yaml").models}
    bracket, bolt = by["l_bracket_alu"], by["m6x20_hex_bolt"]

    def resting(vertices, R, x, y):
        return make_T(R, [x, y, -(vertices @ R.T)[:, 2].min()])

    # the bracket turned 20° about z from its CAD file's axes (centred on its axis-aligned box), in
    # the model's canonical frame (its oriented box's axes)
    in_file = bracket.mesh.vertices @ bracket.file_T_model[:3, :3].T + bracket.file_T_model[:3, 3]
    centre = (in_file.min(axis=0) + in_file.max(axis=0)) / 2
    Ta = resting(in_file - centre, Rotation.from_euler("z", 20, degrees=True).as_matrix(), 0.45, 0.0) \
        @ make_T(np.eye(3), -centre) @ bracket.file_T_model
    Tb = resting(bolt.mesh.vertices, Rotation.from_euler("zy", [70, 90], degrees=True).as_matrix(), bolt_x, 0.005)
    P = bolt.mesh.sample(3000, seed=sample_seed) @ Tb[:3, :3].T + Tb[:3, 3]
    assert not bracket.mesh.contains((P - Ta[:3, 3]) @ Ta[:3, :3]).any()       # touching, not intersecting
    return by, Ta, Tb


@pytest.mark.slow  # two fits of an L bracket and a bolt on an ideal field (~20 s on 2 cores)
def test_an_l_bracket_and_the_bolt_touching_it_are_both_found():
    """One 68 × 50 mm cluster whose centre lies in neither part: at its centre alone the bracket
    comes out turned over and the bolt is missed; with the cluster's seeds both are found."""
    from fitngp.fitting.fitness import beta_length
    from fitngp.fitting.ideal import IdealDensity
    from fitngp.fitting.optimise import fit_objects
    from fitngp.fitting.proposals import propose_from_density

    by, Ta, Tb = _bracket_and_bolt(0.4155)
    bracket, bolt = by["l_bracket_alu"], by["m6x20_hex_bolt"]
    field = IdealDensity([bracket.mesh, bolt.mesh], [Ta, Tb])
    models = [by[n] for n in ("m3_nut", "m6x20_hex_bolt", "m6_washer", "m10_washer", "l_bracket_alu")]

    def found(cfg):
        (prop,), _ = propose_from_density(field, [0.36, -0.09, 0.0], [0.56, 0.09, 0.06], 0.0,
                                          voxel=cfg.proposal_voxel_m, beta_len=beta_length(cfg),
                                          seeds=cfg.cluster_seeds)
        assert isinstance(prop, Proposal) and np.linalg.norm(prop.extent[:2]) > 0.08
        out = {}
        for r in fit_objects(field, models, [prop], cfg, table_z=0.0):
            for m, T in ((bracket, Ta), (bolt, Tb)):
                if r.model == m.name and np.linalg.norm(r.base_T_obj[:3, 3] - T[:3, 3]) < 0.001 \
                        and m.symmetry.rotation_error_deg(r.base_T_obj[:3, :3], T[:3, :3]) < 1.5:
                    out[m.name] = r
        return out

    assert set(found(FitConfig(cluster_seeds=4))) == {"l_bracket_alu", "m6x20_hex_bolt"}
    assert len(found(FitConfig(cluster_seeds=0))) < 2


def test_a_bolt_in_an_l_brackets_corner_does_not_overlap_it_but_a_nut_in_a_bolt_head_does():
    from fitngp.fitting.results import Candidate, _inside_fraction, overlaps
    from fitngp.geometry import make_T

    by, Ta, Tb = _bracket_and_bolt(0.4535, sample_seed=1)               # it lies beside the bracket
    bracket, bolt = by["l_bracket_alu"], by["m6x20_hex_bolt"]
    a, b = Candidate(6, Ta, 0.9, 0, bracket), Candidate(2, Tb, 0.9, 0, bolt)
    local = (bolt.points.astype(float) @ Tb[:3, :3].T + Tb[:3, 3] - Ta[:3, 3]) @ Ta[:3, :3]
    lo, hi = bracket.mesh.bounds
    assert np.all((local > lo) & (local < hi), axis=1).mean() > 0.5      # but mostly in the bracket's box
    assert _inside_fraction(b, a) < 0.05 and not overlaps(a, b, 0.5)
    # a small model sunk into a solid one still overlaps it
    nut = by["m3_nut"]
    head = Candidate(0, make_T(Tb[:3, :3], Tb[:3, 3]), 0.9, 0, nut)
    assert overlaps(b, head, 0.5)
