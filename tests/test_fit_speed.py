"""What the fit's speed-ups promise, each as a property that a wrong implementation breaks:
symmetric hypotheses cover the pose space as well as the full set, a shell bake reads exactly
what a full bake reads where the fit looks, and the polish of a few groups on tight boxes finds
the same poses as on the proposals' whole boxes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from fitngp.fitting.bake import bake_density, bake_occupancy_boxes, shell_mask
from fitngp.fitting.hypotheses import rotation_hypotheses, symmetric_distance_deg, symmetric_hypotheses
from fitngp.fitting.symmetry import parse_symmetry


@pytest.mark.parametrize("name, most", [("cyclic:6", 40), ("dihedral:6", 20), ("revolution", 30),
                                        ("revolution_flip", 16), ("none", 216)])
def test_symmetric_hypotheses_cover_the_poses_as_well_as_the_full_set(name, most):
    sym = parse_symmetry(name)
    full = rotation_hypotheses(216)
    thin = symmetric_hypotheses(216, sym)
    assert len(thin) <= most
    probe = Rotation.random(4000, random_state=7).as_matrix()   # other probes than the thinning's
    plain = symmetric_distance_deg(parse_symmetry("none"), probe, full).min(1).max()
    covered = symmetric_distance_deg(sym, probe, thin).min(1).max()
    # the farthest any pose is from a hypothesis, up to the symmetry: no worse than all 216
    # (within what 4000 random probes resolve of a covering radius: ~2°)
    assert covered <= plain + 2.0, (covered, plain)
    # and every kept rotation is one of the 216 (a subset, in the spiral's order)
    idx = [int(np.argmin(np.abs(full - R).sum((1, 2)))) for R in thin]
    assert np.allclose(full[idx], thin) and idx == sorted(idx)


def test_symmetric_distance_matches_the_metric_of_the_errors():
    R = rotation_hypotheses(40)
    for name in ("cyclic:6", "dihedral:6", "revolution_flip", "none"):
        sym = parse_symmetry(name)
        D = symmetric_distance_deg(sym, R, R[:5])
        ref = np.array([[sym.rotation_error_deg(a, b) for b in R[:5]] for a in R])
        assert np.allclose(D, ref, atol=1e-3), name  # arccos near 0°: ~1e-5° of rounding


class _Blob:
    """σ of a soft ball (a DensityField): something with structure to bake."""

    device = torch.device("cpu")

    def density(self, pts: torch.Tensor) -> torch.Tensor:
        r = torch.linalg.norm(pts - torch.tensor([0.01, 0.0, 0.005]), dim=1)
        return 5000.0 * torch.sigmoid((0.006 - r) / 0.0004)


def test_a_shell_bake_reads_what_the_full_bake_reads_near_its_points():
    lo, hi, vox = np.array([0.0, -0.01, 0.0]), np.array([0.02, 0.01, 0.012]), 0.00025
    pts = np.clip(np.random.default_rng(0).normal([0.01, 0.0, 0.005], 0.003, (300, 3)), lo + 0.002, hi - 0.002)
    mask = shell_mask(pts, lo, hi, vox, 0.001)
    assert 0.02 < mask.mean() < 0.8          # a shell, not the box
    full, _ = bake_density(_Blob(), lo, hi, vox)
    part, _ = bake_density(_Blob(), lo, hi, vox, mask=mask)
    m = torch.as_tensor(mask)
    assert torch.allclose(part[m], full[m], rtol=1e-6) and float(part[~m].abs().max()) == 0.0
    # every cell a point within the margin reads has all 8 corners baked
    grids_full = bake_occupancy_boxes(_Blob(), lo[None], hi[None], vox, 0.001)
    grids_part = bake_occupancy_boxes(_Blob(), lo[None], hi[None], vox, 0.001, masks=[mask])
    from fitngp.fitting.fitness import trilinear

    near = pts[None] + np.random.default_rng(1).uniform(-0.0009, 0.0009, (1, 300, 3))
    q = torch.as_tensor(near, dtype=torch.float32)
    a, _ = trilinear(grids_full, q, torch.zeros(1, dtype=torch.int64), grad=False)
    b, _ = trilinear(grids_part, q, torch.zeros(1, dtype=torch.int64), grad=False)
    assert torch.allclose(a, b)


@pytest.mark.slow
def test_the_fast_fit_on_the_ideal_scene_finds_every_part_as_the_full_hypothesis_set_does():
    """Scene m8_1 on the ideal density: the defaults (symmetric hypotheses, polish of the groups
    that can win on shell bakes) find all 11 parts with the right model, each within 0.3 mm /
    1.5° of the truth, and within 0.1 mm / 1° of the fit with all 216 hypotheses and the polish
    of every group on the whole boxes."""
    from fitngp.fitting.catalogue import load_catalogue
    from fitngp.fitting.config import FitConfig
    from fitngp.fitting.fitness import beta_length
    from fitngp.fitting.ideal import IdealDensity
    from fitngp.fitting.metrics import match_to_truth
    from fitngp.fitting.optimise import fit_objects
    from fitngp.fitting.proposals import propose_from_density
    from fitngp.resources import config_dir
    from fitngp.sim.scene import load_scene

    torch.set_num_threads(1)
    scene = load_scene("m8_1")
    ideal = IdealDensity([o.mesh for o in scene.objects], [o.base_T_obj for o in scene.objects])
    cfg = FitConfig()
    c = np.array([scene.centre[0], scene.centre[1], scene.table_z])
    props, _ = propose_from_density(ideal, c + [-0.1, -0.1, -0.01], c + [0.1, 0.1, 0.06], scene.table_z,
                                    voxel=cfg.proposal_voxel_m, beta_len=beta_length(cfg))
    cat = load_catalogue(config_dir() / "objects" / "m8.yaml")
    truth = [(o.model, o.base_T_obj) for o in scene.objects]
    fast = fit_objects(ideal, cat, props, cfg, table_z=scene.table_z)
    full = fit_objects(ideal, cat, props, replace(cfg, symmetric_hypotheses=False, polish_gap=1.0),
                       table_z=scene.table_z)
    by_truth = {}
    for label, res in (("fast", fast), ("full", full)):
        pairs = match_to_truth([(r.model, r.base_T_obj) for r in res], truth)
        assert all(ei is not None and res[ei].model == truth[ti][0] for ti, ei in pairs), label
        by_truth[label] = {ti: res[ei].base_T_obj for ti, ei in pairs}
    for ti, o in enumerate(scene.objects):
        sym = parse_symmetry(o.symmetry)
        a, b = by_truth["fast"][ti], by_truth["full"][ti]
        assert np.linalg.norm(a[:3, 3] - o.base_T_obj[:3, 3]) < 3e-4, o.name
        assert sym.rotation_error_deg(a[:3, :3], o.base_T_obj[:3, :3]) < 1.5, o.name
        assert np.linalg.norm(a[:3, 3] - b[:3, 3]) < 1e-4, o.name
        assert sym.rotation_error_deg(a[:3, :3], b[:3, :3]) < 1.0, o.name
