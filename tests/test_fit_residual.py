"""The second pass on the matter the accepted parts leave (fitting/residual.py): a small part
touching a larger one is one cluster with it; the first pass finds the larger part, the second
finds the small one in what is left, and holds it to a stricter fitness."""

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
from fitngp.fitting.models import model_from_mesh
from fitngp.fitting.proposals import propose_from_density
from fitngp.fitting.residual import ExplainedAway
from fitngp.fitting.workflow import fit
from fitngp.geometry import make_T

torch.set_num_threads(1)  # see test_fit_core.py
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scene():
    nut = next(m for m in load_catalogue(ROOT / "config" / "objects" / "m8.yaml").models if m.name == "m8_nut")
    washer = model_from_mesh(trimesh.creation.annulus(0.0027, 0.0050, 0.0012), "m5_washer", "revolution_flip")
    T_nut = make_T(np.eye(3), [0.45, 0.0, 0.0034])
    # the washer 0.3 mm from the nut's corner: one cluster at the proposals' 1 mm voxels
    T_washer = make_T(np.eye(3), [0.45 + 0.0075 + 0.0050 + 0.0003, 0.002, 0.0006])
    ideal = IdealDensity([nut.mesh, washer.mesh], [T_nut, T_washer], table_z=0.0)
    props, _ = propose_from_density(ideal, np.array([0.40, -0.05, 0.0]), np.array([0.50, 0.05, 0.03]), 0.0)
    return nut, washer, T_nut, T_washer, ideal, props


def test_the_field_without_a_fitted_part_keeps_only_what_it_leaves(scene):
    nut, washer, T_nut, T_washer, ideal, _ = scene
    residual = ExplainedAway(ideal, [(nut, T_nut)], 0.001)
    q = torch.tensor(np.array([T_nut[:3, 3] + [-0.0054, 0.0, 0.0], T_nut[:3, 3] + [-0.0054, 0.0, 0.0040],
                               T_washer[:3, 3] + [0.0038, 0.0, 0.0], [0.40, 0.04, 0.002]]), dtype=torch.float32)
    # inside the nut's wall, 0.6 mm above its top face (within the gap), the washer's far ring, empty space
    assert residual.explained(q).tolist() == [True, True, False, False]
    s0, s1 = ideal.density(q), residual.density(q)
    assert float(s1[0]) == 0.0 and float(s1[1]) == 0.0
    assert float(s1[2]) == pytest.approx(float(s0[2])) and float(s0[2]) > 1000.0


def test_a_small_part_touching_a_fitted_one_is_found_in_what_it_leaves(scene):
    nut, washer, T_nut, T_washer, ideal, props = scene
    assert len(props) == 1   # one cluster holds both
    cfg = replace(FitConfig(), min_coverage=0.0, residual_min_mm3=40.0)
    first, _ = fit(ideal, [nut, washer], props, replace(cfg, residual_min_mm3=0.0), 0.0)
    assert [r.model for r in first] == ["m8_nut"]
    both, report = fit(ideal, [nut, washer], props, cfg, 0.0)
    got = {r.model: r for r in both}
    assert sorted(got) == ["m5_washer", "m8_nut"]
    assert np.linalg.norm(got["m8_nut"].base_T_obj[:3, 3] - T_nut[:3, 3]) < 0.0003
    assert np.linalg.norm(got["m5_washer"].base_T_obj[:3, 3] - T_washer[:3, 3]) < 0.0003
    assert report["residual"]["results"] == ["m5_washer_1"] and got["m5_washer"].extra["from_residual"]
    # held to the second pass's bar, the same washer is not an object: the second pass reports its
    # cluster, apart from the fit's unexplained clusters (what a part leaves is mostly its blur)
    strict, report = fit(ideal, [nut, washer], props, replace(cfg, residual_min_fitness=0.95), 0.0)
    assert [r.model for r in strict] == ["m8_nut"]
    assert report["residual"]["unexplained"] and not report.get("unexplained")


def _nut_beside_rod(*more: tuple[trimesh.Trimesh, np.ndarray]):
    """(the M8 nut, its pose, the ideal density of the nut 0.6 mm from an unknown 60 mm rod standing
    on the table, and of ``more`` (mesh, pose) pairs)."""
    nut = next(m for m in load_catalogue(ROOT / "config" / "objects" / "m8.yaml").models if m.name == "m8_nut")
    T_nut = make_T(np.eye(3), [0.45, 0.0, 0.0034])
    rod = trimesh.creation.cylinder(radius=0.004, height=0.060)
    T_rod = make_T(np.eye(3), [0.45 + 0.0072 + 0.0006 + 0.004, 0.0, 0.030])
    meshes, poses = [nut.mesh, rod, *(m for m, _ in more)], [T_nut, T_rod, *(T for _, T in more)]
    return nut, T_nut, IdealDensity(meshes, poses, table_z=0.0)


def test_a_part_beside_matter_no_model_explains_is_found_from_the_clusters_seeds():
    """A nut 0.6 mm from an unknown rod standing on the table: one cluster, four times the nut's
    volume, where the first pass, its hypotheses started at the cluster's centre, accepts nothing;
    fitted again from the cluster's k-means seeds (fit.split_seeds), the nut is taken on its own
    fitness and clutter, and the cluster leaves the unexplained list."""
    nut, T_nut, ideal = _nut_beside_rod()
    props, _ = propose_from_density(ideal, np.array([0.40, -0.05, 0.0]), np.array([0.50, 0.05, 0.03]), 0.0)
    assert len(props) == 1 and props[0].volume_mm3 > 3.0 * nut.volume_mm3
    cfg = replace(FitConfig(), split_min_mm3=1000.0)
    first, report = fit(ideal, [nut], props, replace(cfg, split_seeds=0), 0.0)
    assert first == [] and report["unexplained"]
    found, report = fit(ideal, [nut], props, cfg, 0.0)
    assert [r.model for r in found] == ["m8_nut"] and found[0].extra["from_split"]
    assert np.linalg.norm(found[0].base_T_obj[:3, 3] - T_nut[:3, 3]) < 0.0003
    assert nut.symmetry.rotation_error_deg(found[0].base_T_obj[:3, :3], T_nut[:3, :3]) < 1.0
    assert report["split"]["results"] == ["m8_nut_1"] and not report["unexplained"]
    # held to a fitness it cannot reach, the nut is not taken and the cluster stays unexplained
    strict, report = fit(ideal, [nut], props, replace(cfg, residual_min_fitness=0.99), 0.0)
    assert strict == [] and report["unexplained"]


def test_only_the_largest_unexplained_clusters_are_fitted_again():
    """fit.split_max_clusters bounds the cost: of two clusters where nothing was accepted, a cap of
    one fits again only the larger (an unknown block, where nothing is taken), and the nut beside
    the rod stays unfound; the default cap takes both."""
    from fitngp.fitting.residual import split_proposals

    block = trimesh.creation.box((0.030, 0.030, 0.010))
    nut, _, ideal = _nut_beside_rod((block, make_T(np.eye(3), [0.45, -0.035, 0.005])))
    props, _ = propose_from_density(ideal, np.array([0.40, -0.06, 0.0]), np.array([0.50, 0.05, 0.07]), 0.0)
    assert len(props) == 2 and props[0].volume_mm3 > props[1].volume_mm3   # the block's is the larger
    cfg = replace(FitConfig(), split_min_mm3=1000.0)
    assert [p for p, _ in split_proposals(ideal, props, [], 0.0, replace(cfg, split_max_clusters=1))] == [0]
    assert [p for p, _ in split_proposals(ideal, props, [], 0.0, cfg)] == [0, 1]
    one, report = fit(ideal, [nut], props, replace(cfg, split_max_clusters=1), 0.0)
    assert one == [] and report["split"]["clusters"] == [0]


def test_the_split_pass_reports_its_progress_and_a_stop_reaches_it():
    """The split pass can take minutes: it reports its own fraction as ``split`` after the first
    pass's ``fit`` reached 1, up to 1; a caller whose progress raises (the cell's stop check) ends the
    fit inside that pass."""
    nut, _, ideal = _nut_beside_rod()
    props, _ = propose_from_density(ideal, np.array([0.40, -0.05, 0.0]), np.array([0.50, 0.05, 0.03]), 0.0)
    cfg = replace(FitConfig(), split_min_mm3=1000.0)
    calls: list[tuple[str, float]] = []
    found, _ = fit(ideal, [nut], props, cfg, 0.0, progress=lambda ph, f: calls.append((ph, f)))
    assert [r.model for r in found] == ["m8_nut"]
    phases = [ph for ph, _ in calls]
    k = phases.index("split")
    assert set(phases[:k]) <= {"bake", "fit"} and calls[k - 1] == ("fit", 1.0)
    split = [f for ph, f in calls[k:] if ph == "split"]
    assert len(split) >= 3 and split[-1] == 1.0 and split == sorted(split)
    assert set(phases[k:]) <= {"split", "residual"}

    class Stop(Exception):
        """What the cell's stop check raises inside a progress callback."""

    def stop_in_split(ph: str, f: float) -> None:
        if ph == "split":
            raise Stop

    with pytest.raises(Stop):
        fit(ideal, [nut], props, cfg, 0.0, progress=stop_in_split)
