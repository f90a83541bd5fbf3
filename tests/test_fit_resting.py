"""A large part starts in its resting poses on the table (hypotheses.resting_hypotheses): the even
set over SO(3), 37° apart, moves a 150 mm plate's rim by 55 mm between neighbours, beyond where the
optimiser is drawn in."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fitngp.fitting.config import FitConfig


def _models():
    from fitngp.fitting.catalogue import load_catalogue
    from fitngp.resources import config_dir

    return {m.name: m for m in load_catalogue(config_dir() / "realistic" / "catalogue.yaml", n_points=512).models}


def test_the_resting_hypotheses_lie_on_the_table_and_turn_in_steps_that_move_the_rim_by_the_sweep():
    from scipy.spatial.transform import Rotation

    from fitngp.fitting.hypotheses import resting_hypotheses

    plate = _models()["base_plate_alu"]
    R, o = resting_hypotheses(plate, 0.005, 0.02)
    assert R.shape[1:] == (3, 3) and o.shape == (len(R), 3)
    assert np.allclose(np.einsum("hij,hkj->hik", R, R), np.eye(3), atol=1e-9)
    v = np.einsum("hij,nj->hni", R, plate.mesh.vertices) + o[:, None, :]
    # every hypothesis stands on the table (its lowest point at z = 0) over the point it was put at
    assert np.allclose(v[:, :, 2].min(1), 0.0, atol=1e-9)
    assert np.allclose((v[:, :, :2].min(1) + v[:, :, :2].max(1)) / 2, 0.0, atol=1e-9)
    # the plate's resting poses: on either face (its thin side, 8 mm, vertical) and, less likely, on edges
    heights = np.round(v[:, :, 2].max(1) * 1000)
    assert {8.0} <= set(heights) and sum(heights == 8.0) >= len(R) // 3
    # the turn about the vertical: neighbours of one resting pose move the rim by at most the sweep
    flat = np.nonzero(heights == 8.0)[0]
    ang = Rotation.from_matrix(np.einsum("ji,jk->ik", R[flat[0]], R[flat[1]])).magnitude()
    assert ang * plate.radius <= 0.005 + 1e-9
    # any turn of a face-down plate is within half a step of a hypothesis
    target = Rotation.from_euler("z", 33.3, degrees=True).as_matrix() @ R[flat[0]]
    err = Rotation.from_matrix(np.einsum("hji,jk->hik", R, target)).magnitude().min()
    assert err * plate.radius <= 0.0025 + 1e-6


HYPOTHESES = 24
"""A coarse even set: on the ideal field's crisp surface the 216 find the plate, on the realistic
suite's soft one they did not (docs/fit.md, "Large parts start in their resting poses")."""


@pytest.mark.slow  # a 150 mm plate on an ideal field, fitted twice (~40 s on 2 cores)
def test_a_large_plate_turned_on_the_table_is_found_from_its_resting_poses():
    from scipy.spatial.transform import Rotation

    from fitngp.fitting.fitness import beta_length
    from fitngp.fitting.ideal import IdealDensity
    from fitngp.fitting.optimise import fit_objects
    from fitngp.fitting.proposals import propose_from_density
    from fitngp.geometry import make_T

    plate = _models()["base_plate_alu"]
    R = Rotation.from_euler("xz", [90, 33.3], degrees=True).as_matrix()   # face down (its 8 mm along z)
    assert np.ptp((plate.mesh.vertices @ R.T)[:, 2]) == pytest.approx(0.008, abs=1e-4)
    T = make_T(R, [0.5, 0.0, -(plate.mesh.vertices @ R.T)[:, 2].min()])
    field = IdealDensity([plate.mesh], [T], voxel=4e-4)
    cfg = FitConfig(hypotheses=HYPOTHESES)
    (prop,), _ = propose_from_density(field, [0.38, -0.12, 0.0], [0.62, 0.12, 0.04], 0.0,
                                      voxel=cfg.proposal_voxel_m, beta_len=beta_length(cfg))

    def error(c: FitConfig) -> tuple[float, float]:
        out = fit_objects(field, [plate], [prop], c, table_z=0.0)
        if not out:
            return np.inf, np.inf
        r = out[0]
        return (float(np.linalg.norm(r.base_T_obj[:3, 3] - T[:3, 3])) * 1000,
                plate.symmetry.rotation_error_deg(r.base_T_obj[:3, :3], T[:3, :3]))

    mm, deg = error(cfg)
    assert mm < 0.5 and deg < 0.5
    # from the even set over SO(3) alone, as coarse, the plate is not found there
    mm, deg = error(replace(cfg, resting_min_diameter_m=1.0))
    assert not (mm < 0.5 and deg < 0.5)
