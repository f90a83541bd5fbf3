"""The fit's building blocks: symmetry, models, catalogue errors, occupancy bake, gradients, optimiser."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from fitngp.errors import InputError
from fitngp.fitting.bake import bake_occupancy_boxes, proposal_boxes
from fitngp.fitting.catalogue import load_catalogue
from fitngp.fitting.config import FitConfig
from fitngp.fitting.fitness import OccupancyGrids, SampleSet, beta_length, fitness_direct, trilinear
from fitngp.fitting.hypotheses import covering_radius_deg, rotation_hypotheses
from fitngp.fitting.ideal import IdealDensity
from fitngp.fitting.models import model_from_mesh
from fitngp.fitting.optimise import Batch, optimise_fast, optimise_plain
from fitngp.fitting.symmetry import parse_symmetry
from fitngp.geometry import make_T

# one thread: on a shared 2-core machine two OpenMP threads stall at every op's barrier
# (a 2 s fit took 110 s under a load of 7); bench/fit_bench.py measures 1 and 2 threads
torch.set_num_threads(1)
MESHES = Path(__file__).resolve().parents[1] / "config" / "meshes"


def nut_mesh_mm() -> trimesh.Trimesh:
    """An M8 nut (ISO 4032) as a hex prism with a hole, centred: a stand-in for a shipped mesh."""
    from shapely.geometry import Point, Polygon

    hexo = Polygon([(7.2 * np.cos(a), 7.2 * np.sin(a)) for a in np.arange(6) * np.pi / 3])
    m = trimesh.creation.extrude_polygon(hexo.difference(Point(0, 0).buffer(4.0, 32)), 6.8)
    m.apply_translation(-m.bounds.mean(axis=0))
    return m


@pytest.fixture(scope="module")
def nut():
    return model_from_mesh(nut_mesh_mm(), "m8_nut", "dihedral:6", units_to_m=1e-3)


# ---------------------------------------------------------------------------------------------
# symmetry


def test_symmetry_names_and_errors():
    nut = parse_symmetry("dihedral:6")
    R = Rotation.from_euler("xyz", [0.3, -0.2, 1.0]).as_matrix()
    for S in nut.elements():
        assert nut.rotation_error_deg(R @ S, R) == pytest.approx(0.0, abs=1e-5)
    assert nut.rotation_error_deg(R @ Rotation.from_euler("z", 30, degrees=True).as_matrix(), R) == pytest.approx(30)
    assert len(nut.elements()) == 12
    rev = parse_symmetry("revolution_flip")
    tilt = Rotation.from_euler("x", 7, degrees=True).as_matrix()
    spin = Rotation.from_euler("z", 123, degrees=True).as_matrix()
    assert rev.rotation_error_deg(R @ spin @ tilt, R) == pytest.approx(7.0, abs=1e-6)
    assert rev.rotation_error_deg(R @ np.diag([1.0, -1, -1]), R) == pytest.approx(0.0, abs=1e-5)
    assert parse_symmetry("revolution").rotation_error_deg(R @ np.diag([1.0, -1, -1]), R) == pytest.approx(180)
    C = nut.canonical(R)
    assert nut.rotation_error_deg(C, R) == pytest.approx(0.0, abs=1e-5)
    assert np.allclose(nut.canonical(C @ nut.elements()[7]), C, atol=1e-9)
    Cr = rev.canonical(R)
    assert np.allclose(rev.canonical(Cr @ spin), Cr, atol=1e-9)
    for bad in ("hexagonal", "cyclic:0", "dihedral:x", "cyclic"):
        with pytest.raises(ValueError, match="symmetry|N must"):
            parse_symmetry(bad)


def test_super_fibonacci_is_even():
    R = rotation_hypotheses(216)
    assert np.allclose(np.einsum("nij,nkj->nik", R, R), np.eye(3), atol=1e-9)
    assert np.array_equal(R, rotation_hypotheses(216))  # deterministic
    random_cover = covering_radius_deg(Rotation.random(216, random_state=3).as_matrix())
    assert covering_radius_deg(R) < 0.85 * random_cover


# ---------------------------------------------------------------------------------------------
# models


def test_normals_outward_on_a_broken_mesh():
    """A box with a missing face and a third of its triangles flipped: normals still outward."""
    box = trimesh.creation.box((0.02, 0.03, 0.01))
    faces = box.faces.copy()
    faces[::3] = faces[::3, ::-1]
    broken = trimesh.Trimesh(box.vertices, faces[2:], process=False)
    assert not broken.is_watertight
    m = model_from_mesh(broken, "box", "none", n_points=600)
    assert m.normals_flipped > 0
    # for a box: outward = the normal points away from the centre along its own axis
    assert (np.einsum("ij,ij->i", m.normals, m.points) > 0).mean() > 0.99


def test_nut_hole_normals_point_at_the_axis(nut):
    r = np.linalg.norm(nut.points[:, :2], axis=1)
    hole = (r < 4.1e-3) & (np.abs(nut.points[:, 2]) < 3.3e-3)
    assert hole.sum() > 50
    radial = np.einsum("ij,ij->i", nut.normals[hole, :2], nut.points[hole, :2]) / r[hole]
    assert (radial < -0.9).all()
    assert nut.diameter == pytest.approx(0.0159, abs=2e-4)


def _spacer_mm() -> trimesh.Trimesh:
    """An aluminium spacer: a tube 10 mm across, 20 mm long, with a 5.3 mm bore."""
    return trimesh.creation.annulus(r_min=2.65, r_max=5.0, height=20.0, sections=64)


def test_a_bore_no_camera_sees_is_sampled_thinly_and_a_convex_part_keeps_its_samples():
    """The middle of a long bore is open to under 15 % of its hemisphere, the outside of the tube to
    about half or more; the model's samples there are thinned (a third of the area, under a sixth of
    the samples), while a box, open everywhere, keeps exactly the samples it had without the rule."""
    from fitngp.fitting.models import sample_surface, surface_openness

    tube = _spacer_mm()
    P, N, _ = sample_surface(tube, 3000, seed=1)
    o = surface_openness(tube, P, N)
    r = np.hypot(P[:, 0], P[:, 1])
    bore_mid = (r < 2.7) & (np.abs(P[:, 2]) < 5.0)
    outer = r > 4.95
    assert bore_mid.sum() > 100 and np.percentile(o[bore_mid], 95) < 0.15
    assert o[outer].min() > 0.45
    m = model_from_mesh(tube, "spacer", "revolution_flip", units_to_m=1e-3)
    in_bore = np.hypot(m.points[:, 0], m.points[:, 1]) < 2.7e-3
    assert len(m.points) == 1280 and in_bore.mean() < 1 / 6
    assert 0.7 < m.meta["open_fraction"] < 0.85
    full = model_from_mesh(tube, "spacer", "revolution_flip", units_to_m=1e-3, openness_tau=0.0)
    assert (np.hypot(full.points[:, 0], full.points[:, 1]) < 2.7e-3).mean() > 0.3
    box = trimesh.creation.box((20.0, 30.0, 10.0))
    kept = model_from_mesh(box, "box", "none", units_to_m=1e-3)
    plain = model_from_mesh(box, "box", "none", units_to_m=1e-3, openness_tau=0.0)
    assert np.array_equal(kept.points, plain.points) and kept.meta["open_fraction"] == 1.0


def test_a_lying_spacer_whose_field_fills_its_bore_scores_on_what_the_cameras_see():
    """A field trained on a spacer lying on the table fills its bore (no camera looks along it): at
    the true pose the spacer's fitness, read with the trained field's bands, is 0.1 higher with the
    hidden bore thinned out than with it counted."""
    from fitngp.fitting.ideal import IdealDensity

    T = make_T(Rotation.from_euler("y", 90, degrees=True).as_matrix(), [0.45, 0.0, 0.005])
    filled = trimesh.creation.cylinder(radius=5.0, height=20.0, sections=64).apply_scale(1e-3)
    field = IdealDensity([filled], [T], table_z=0.0)
    cfg = FitConfig(delta_in=0.001, delta_n=0.001)
    seen = model_from_mesh(_spacer_mm(), "spacer", "revolution_flip", units_to_m=1e-3)
    counted = model_from_mesh(_spacer_mm(), "spacer", "revolution_flip", units_to_m=1e-3, openness_tau=0.0)
    f_seen = fitness_direct(field, seen, T[None], cfg)[0]
    f_counted = fitness_direct(field, counted, T[None], cfg)[0]
    assert f_seen > f_counted + 0.1 and f_seen > 0.6


def test_wrong_symmetry_is_refused():
    box = trimesh.creation.box((20.0, 30.0, 10.0))
    model_from_mesh(box, "box", "dihedral:2", units_to_m=1e-3)
    with pytest.raises(ValueError, match="not dihedral:4-symmetric"):
        model_from_mesh(box, "box", "dihedral:4", units_to_m=1e-3)


def _write_catalogue(tmp_path: Path, entry: str) -> Path:
    p = tmp_path / "objects.yaml"
    p.write_text("objects:\n  - name: m8_nut\n    mesh: nut.ply\n    units: mm\n    symmetry: dihedral:6\n"
                 + entry)
    nut_mesh_mm().export(tmp_path / "nut.ply")
    return p


@pytest.mark.parametrize("entry, field, words", [
    ("  - name: bolt\n    mesh: missing.ply\n    units: mm\n    symmetry: none\n", "mesh", "no such mesh"),
    ("  - name: pts\n    mesh: points.ply\n    units: mm\n    symmetry: none\n", "mesh", "no faces"),
    ("  - name: big_nut\n    mesh: nut.ply\n    units: m\n    symmetry: dihedral:6\n", "units", "units are probably"),
    ("  - name: odd\n    mesh: nut.ply\n    units: mm\n    symmetry: hexagonal\n", "symmetry", "unknown symmetry"),
    ("  - name: many\n    mesh: nut.ply\n    units: mm\n    symmetry: none\n    count: lots\n", "count",
     "whole number"),
])
def test_bad_catalogue_gets_one_clear_message(tmp_path, entry, field, words):
    p = _write_catalogue(tmp_path, entry)
    trimesh.PointCloud(np.random.default_rng(0).random((50, 3))).export(tmp_path / "points.ply")
    with pytest.raises(InputError) as e:
        load_catalogue(p)
    msg = str(e.value)
    assert str(p) in msg and "objects[1:" in msg and f".{field}:" in msg and words in msg
    assert ":" + str(6 if field != "count" else 10) in msg or f"{p}:" in msg


def test_shipped_catalogue_loads():
    cat = load_catalogue(Path(__file__).resolve().parents[1] / "config" / "objects" / "m8.yaml")
    assert [m.name for m in cat.models] == ["m8_nut", "m8x25_hex_bolt", "m8x30_hex_bolt", "m8x25_socket_screw"]
    nut = cat.models[0]
    assert nut.extents[0] * 1000 == pytest.approx(14.4, abs=0.1) and len(nut.points) == 1280


# ---------------------------------------------------------------------------------------------
# occupancy, bake, gradients


def test_trilinear_gradient_is_the_derivative():
    torch.manual_seed(0)
    nodes = torch.rand(9, 7, 8, dtype=torch.float32)
    grids = OccupancyGrids.from_nodes([nodes], torch.zeros(1, 3), 0.001)
    # inside the interior cells (the outermost layer of cells reads 0 by design)
    pts = (torch.rand(1, 400, 3) * torch.tensor([0.0057, 0.0037, 0.0047]) + 0.00105).requires_grad_(True)
    val, g = trilinear(grids, pts, torch.zeros(1, dtype=torch.int64))
    (auto,) = torch.autograd.grad(val.sum(), pts)
    assert torch.allclose(g, auto, rtol=1e-4, atol=1e-2)
    # and the value is the trilinear interpolation of the nodes
    u = (pts.detach()[0] / 0.001).numpy()
    from scipy.ndimage import map_coordinates

    ref = map_coordinates(nodes.numpy().astype(np.float64), u.T, order=1)
    assert np.allclose(val.detach()[0].numpy(), ref, atol=1e-5)
    outside = torch.tensor([[[-0.01, 0.002, 0.002], [0.002, 0.05, 0.002], [0.0075, 0.003, 0.003]]])
    v_out, g_out = trilinear(grids, outside, torch.zeros(1, dtype=torch.int64))
    assert torch.all(v_out == 0) and torch.all(g_out == 0)


def test_baked_and_direct_fitness_agree(nut):
    T_true = make_T(Rotation.from_euler("xyz", [0.4, -0.3, 0.9]).as_matrix(), [0.45, 0.01, 0.02])
    ideal = IdealDensity([nut.mesh], [T_true], eps=4e-4)
    cfg = FitConfig()
    poses = [T_true]
    rng = np.random.default_rng(1)
    for _ in range(5):
        dR = Rotation.from_rotvec(rng.normal(size=3) * 0.15).as_matrix()
        poses.append(make_T(dR @ T_true[:3, :3], T_true[:3, 3] + rng.normal(size=3) * 0.0015))
    poses = np.stack(poses)
    direct = fitness_direct(ideal, nut, poses, cfg)
    lo, hi = proposal_boxes(T_true[:3, 3][None], None, nut.radius, 0.011)
    grids = bake_occupancy_boxes(ideal, lo, hi, cfg.voxel_m, beta_length(cfg))
    S = SampleSet.build([nut], cfg, torch.device("cpu"))
    from fitngp.fitting.optimise import _evaluate

    P = torch.as_tensor(poses, dtype=torch.float32)
    f, _, _ = _evaluate(grids, S, P[:, :3, :3], P[:, :3, 3], torch.zeros(6, dtype=torch.int64),
                        torch.zeros(6, dtype=torch.int64), S.n_points, 10**7, grad=False)
    assert direct[0] > 0.9
    assert np.abs(f.numpy() - direct).max() < 0.03
    assert np.argmax(f.numpy()) == np.argmax(direct) == 0


# ---------------------------------------------------------------------------------------------
# the optimiser against an ideal density


def _nut_problem(nut, H: int):
    T_true = make_T(Rotation.from_euler("xyz", [0.05, 0.02, 0.7]).as_matrix(), [0.45, 0.01, 0.0034])
    ideal = IdealDensity([nut.mesh], [T_true])
    cfg = FitConfig(hypotheses=H)
    centre = T_true[:3, 3] + np.array([0.003, -0.002, 0.002])  # a coarse proposal
    lo, hi = proposal_boxes(centre[None], None, nut.radius, 0.011)
    grids = bake_occupancy_boxes(ideal, lo, hi, cfg.voxel_m, beta_length(cfg))
    S = SampleSet.build([nut], cfg, torch.device("cpu"))
    R = torch.as_tensor(rotation_hypotheses(H), dtype=torch.float32)
    z = torch.zeros(H, dtype=torch.int64)
    batch = Batch(R, torch.as_tensor(np.tile(centre, (H, 1)), dtype=torch.float32), z, z, z)
    return T_true, grids, S, batch, cfg


def test_fast_fit_finds_a_nut_to_a_tenth_of_a_mm(nut):
    T_true, grids, S, batch, cfg = _nut_problem(nut, 216)
    res = optimise_fast(grids, S, batch, cfg)
    k = int(np.argmax(res.fitness))
    assert np.linalg.norm(res.t[k] - T_true[:3, 3]) * 1000 < 0.15
    assert nut.symmetry.rotation_error_deg(res.R[k], T_true[:3, :3]) < 1.0
    assert len(res.ids) < 216 / 5  # pruned
    assert res.point_lookups < 216 * 200 * 2560 / 5


def test_plain_fit_agrees(nut):
    T_true, grids, S, batch, cfg = _nut_problem(nut, 12)
    res = optimise_plain(grids, S, batch, cfg)
    k = int(np.argmax(res.fitness))
    assert np.linalg.norm(res.t[k] - T_true[:3, 3]) * 1000 < 0.3
    assert nut.symmetry.rotation_error_deg(res.R[k], T_true[:3, :3]) < 1.5


def test_pruning_keeps_the_winner(nut):
    """Unpruned, the best hypothesis among those the pruning keeps is as fit as the best of all,
    at the same pose (the nut's 12 symmetric optima tie, so the exact row may differ); pruned,
    the fit ends there too."""
    T_true, grids, S, batch, cfg = _nut_problem(nut, 216)
    full = optimise_fast(grids, S, batch, cfg, prune=False)
    b = int(np.argmax(full.fitness))
    surv = np.isin(full.ids, full.pruned_at[-1][1])
    assert surv.sum() < 216 / 5
    bs = int(np.flatnonzero(surv)[np.argmax(full.fitness[surv])])
    assert full.fitness[b] - full.fitness[bs] < 2e-3
    assert np.linalg.norm(full.t[bs] - full.t[b]) < 1e-4
    assert nut.symmetry.rotation_error_deg(full.R[bs], full.R[b]) < 1.0
    pruned = optimise_fast(grids, S, batch, cfg)
    k = int(np.argmax(pruned.fitness))
    assert abs(pruned.fitness[k] - full.fitness[bs]) < 1e-4
    assert np.linalg.norm(pruned.t[k] - full.t[bs]) < 1e-5


def test_trained_field_bands():
    """Inside-minus-outside bands for trained fields only; the ideal density keeps the paper's."""
    from fitngp.fitting.field import Field
    from fitngp.fitting.fitness import band_offsets
    from fitngp.fitting.optimise import _bands_for

    offs, w = band_offsets(FitConfig(delta_in=0.001, delta_n=0.001))
    assert np.allclose(offs, [-0.001, 0.001]) and np.allclose(w, [1.0, -1.0])
    cfg = FitConfig()
    assert _bands_for(object(), cfg) is cfg
    trained = _bands_for(Field.__new__(Field), cfg)
    assert (trained.delta_in, trained.delta_n) == (0.001, 0.001)
    assert _bands_for(Field.__new__(Field), FitConfig(trained_field_bands=())).delta_n == cfg.delta_n
