"""The spin read from the captured views (fitting/spin_views.py): rendered views of the default
scene's parts, a fit that starts with the spin and the position off, and the cases where the
views do not show the spin."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fitngp.fitting.catalogue import load_catalogue
from fitngp.fitting.config import FitConfig
from fitngp.fitting.spin_views import PosedViews, refine_spin_views
from fitngp.fitting.symmetry import _rot_z
from fitngp.geometry import look_at
from fitngp.sim.render import Renderer
from fitngp.sim.scene import load_scene
from fitngp.sim.world import sim_intrinsics

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scene():
    return load_scene("default")


@pytest.fixture(scope="module")
def models(scene):
    return {m.name: m for m in load_catalogue(ROOT / "config" / "objects" / "m8.yaml").models}


@pytest.fixture(scope="module")
def views(scene):
    """22 views of the default scene from a scan-like hemisphere (0.3 m, elevations 42° and 58°)."""
    K = sim_intrinsics(640, 480)
    centre = np.array([scene.centre[0], scene.centre[1], scene.table_z])
    poses = []
    for elev, n in ((42.0, 14), (58.0, 8)):
        for az in np.linspace(0.0, 360.0, n, endpoint=False) + 7.0:
            e, a = np.radians(elev), np.radians(az)
            eye = centre + 0.3 * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
            poses.append(look_at(eye, centre))
    r = Renderer(scene)
    rng = np.random.default_rng(3)
    images = [r.render(P, K, rng).rgb for P in poses]
    return PosedViews(np.stack(poses), [K] * len(poses), lambda i: images[i])


def _start(obj, spin_deg: float, offset_m) -> np.ndarray:
    T = obj.base_T_obj.copy()
    T[:3, :3] = T[:3, :3] @ _rot_z(np.radians(spin_deg))
    T[:3, 3] += np.asarray(offset_m)
    return T


def _others(scene, models, name):
    return [(models[o.model].mesh, o.base_T_obj) for o in scene.objects if o.name != name]


@pytest.mark.parametrize("name,spin_deg", [("m8x25_socket_screw_1", 12.0), ("m8x25_socket_screw_1", -17.0),
                                           ("m8x30_hex_bolt_1", -8.0)])
def test_spin_is_read_from_the_views(scene, models, views, name, spin_deg):
    obj = next(o for o in scene.objects if o.name == name)
    m = models[obj.model]
    # the fit's position is off too (0.6 mm, ~1 px): the per-view shift must absorb it
    T0 = _start(obj, spin_deg, [0.0004, -0.0003, 0.0003])
    assert m.symmetry.rotation_error_deg(T0[:3, :3], obj.base_T_obj[:3, :3]) > abs(spin_deg) - 0.1
    T, turn, info = refine_spin_views(views, m, T0, FitConfig(), _others(scene, models, name))
    assert turn is not None, info
    assert info["views"] >= 3
    assert m.symmetry.rotation_error_deg(T[:3, :3], obj.base_T_obj[:3, :3]) < 2.0
    # only the spin turns: the position and the axis are kept
    assert np.allclose(T[:3, 3], T0[:3, 3]) and np.allclose(T[:3, 2], T0[:3, 2], atol=1e-9)


@pytest.mark.parametrize("name,spin_deg", [("m8x25_socket_screw_1", 12.0), ("m8x30_hex_bolt_1", -8.0)])
def test_a_colour_ramp_per_label_reads_the_spin_too(scene, models, views, name, spin_deg):
    """fit.spin_views_ramp: each label's colour a plane over the crop (its slopes damped) reads the
    same spins as one colour per label, and its fit of the crop is at least as close."""
    from dataclasses import replace

    from fitngp.fitting.spin_views import _Scorer

    obj = next(o for o in scene.objects if o.name == name)
    m = models[obj.model]
    T0 = _start(obj, spin_deg, [0.0004, -0.0003, 0.0003])
    cfg = replace(FitConfig(), spin_views_ramp=True)
    T, turn, info = refine_spin_views(views, m, T0, cfg, _others(scene, models, name))
    assert turn is not None, info
    assert m.symmetry.rotation_error_deg(T[:3, :3], obj.base_T_obj[:3, :3]) < 2.0
    plain = _Scorer(views, m, obj.base_T_obj, FitConfig(), _others(scene, models, name))
    ramp = _Scorer(views, m, obj.base_T_obj, cfg, _others(scene, models, name))
    assert ramp.score(0.0) <= plain.score(0.0) + 1e-9


def test_the_spin_read_does_not_depend_on_where_the_search_starts(scene, models, views):
    """A socket screw with its position 0.5 mm off, its spin started 12-25° off either way: each
    search ends within 3° (with a shift per view, searched afresh at each spin, these starts ended
    1.2-4.2° off: the score's ripple had two minima 6° apart), and the translation the views share
    is the position's error, to a quarter of a millimetre."""
    obj = next(o for o in scene.objects if o.name == "m8x25_socket_screw_1")
    m = models[obj.model]
    offset = np.array([0.0004, -0.0003, 0.0003])
    for spin_deg in (20.0, -20.0, 12.0, -25.0):
        T0 = _start(obj, spin_deg, offset)
        T, turn, info = refine_spin_views(views, m, T0, FitConfig(), _others(scene, models, "m8x25_socket_screw_1"))
        assert turn is not None, info
        err = m.symmetry.rotation_error_deg(T[:3, :3], obj.base_T_obj[:3, :3])
        assert err < 3.0, (spin_deg, err, info)
        moved = np.asarray(info["translation_mm"]) * 1e-3
        assert np.linalg.norm(moved + offset) < 0.00025, (spin_deg, moved, info)
        assert np.allclose(T[:3, 3], T0[:3, 3])   # the views read the spin; the position stays the fit's


def test_views_without_the_spin_leave_the_pose_alone(scene, models, views):
    obj = next(o for o in scene.objects if o.name == "m8x25_socket_screw_1")
    m = models[obj.model]
    T0 = _start(obj, 10.0, [0.0, 0.0, 0.0])
    cfg = FitConfig()
    # sensor noise instead of the scene: no spin is better than another
    rng = np.random.default_rng(0)
    noise = [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(len(views))]
    noisy = PosedViews(views.poses, views.intrinsics, lambda i: noise[i])
    T, turn, info = refine_spin_views(noisy, m, T0, cfg)
    assert turn is None and np.array_equal(T, T0), info
    # too few views see the socket
    two = PosedViews(views.poses[:2], views.intrinsics[:2], views.load)
    T, turn, info = refine_spin_views(two, m, T0, cfg)
    assert turn is None and np.array_equal(T, T0) and info["views"] < cfg.spin_views_min


def test_a_washer_has_no_spin(views):
    import trimesh

    from fitngp.fitting.models import model_from_mesh

    washer = model_from_mesh(trimesh.creation.annulus(0.0042, 0.008, 0.0016), "washer", "revolution_flip")
    T0 = np.eye(4)
    T0[:3, 3] = [0.45, 0.0, 0.0008]
    T, turn, info = refine_spin_views(views, washer, T0, FitConfig())
    assert turn is None and np.array_equal(T, T0)


def test_images_that_do_not_match_their_intrinsics_are_skipped(scene, models, views):
    obj = next(o for o in scene.objects if o.name == "m8x25_socket_screw_1")
    T0 = _start(obj, 10.0, [0.0, 0.0, 0.0])
    small = PosedViews(views.poses, views.intrinsics, lambda i: np.zeros((240, 320, 3), np.uint8))
    T, turn, info = refine_spin_views(small, models[obj.model], T0, FitConfig())
    assert turn is None and np.array_equal(T, T0) and info["views"] == 0


@pytest.mark.parametrize("fitted_as", ["m8x25_hex_bolt", "m8x25_socket_screw"])
def test_the_views_decide_between_models_the_field_cannot_tell_apart(scene, models, views, fitted_as):
    """An M8x25 socket screw lying down, fitted as the hex bolt or as itself with the other as a
    runner-up 0.001 behind: the views keep (or restore) the socket screw."""
    from fitngp.fitting.optimise import _models_from_views
    from fitngp.fitting.results import FitResult

    obj = next(o for o in scene.objects if o.name == "m8x25_socket_screw_1")
    names = sorted(models)
    other = "m8x25_socket_screw" if fitted_as == "m8x25_hex_bolt" else "m8x25_hex_bolt"
    T = obj.base_T_obj.copy()
    r = FitResult(name=f"{fitted_as}_1", model=fitted_as, model_index=names.index(fitted_as), base_T_obj=T.copy(),
                  fitness=0.50, margin=0.001, symmetry=models[fitted_as].symmetry, runner_up=other,
                  runner_up_model=names.index(other), runner_up_T=T.copy())
    report: dict = {}
    out = _models_from_views(views, [r], [models[n] for n in names], [None] * len(names), FitConfig(), report)
    assert len(out) == 1 and out[0].model == "m8x25_socket_screw" and out[0].name == "m8x25_socket_screw_1"
    entry = report["model_from_views"][f"{fitted_as}_1"]
    assert entry["switched"] is (fitted_as == "m8x25_hex_bolt")
    assert entry["runner_up_score"] != entry["score"]
    assert out[0].model_from == ("views" if entry["switched"] else "field")
    assert models["m8x25_socket_screw"].symmetry.rotation_error_deg(out[0].base_T_obj[:3, :3], T[:3, :3]) < 2.0


@pytest.fixture(scope="module")
def pulley_scene():
    """The realistic catalogue's pulley standing on its flange (a part whose turn-over the field's
    fitness barely sees, a 1.5 mm flange), rendered from 16 scan-like views."""
    from fitngp.sim.scene import Scene, SceneObject

    pulley = load_catalogue(ROOT / "config" / "realistic" / "catalogue.yaml").models
    m = next(p for p in pulley if p.name == "pulley_alu")
    T = np.eye(4)
    T[:3, :3] = _rot_z(np.radians(20.0))
    T[:3, 3] = [0.45, 0.0, -float(m.mesh.vertices[:, 2].min())]   # the flange on the table
    obj = SceneObject("pulley_alu_1", "pulley_alu", T, "revolution", m.mesh)
    sc = Scene("pulley", [obj])
    K = sim_intrinsics(640, 480)
    centre = np.array([0.45, 0.0, 0.0])
    poses = []
    for elev, n in ((40.0, 10), (60.0, 6)):
        for az in np.linspace(0.0, 360.0, n, endpoint=False) + 11.0:
            e, a = np.radians(elev), np.radians(az)
            poses.append(look_at(centre + 0.3 * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)]),
                                 centre))
    r = Renderer(sc)
    rng = np.random.default_rng(5)
    images = [r.render(P, K, rng).rgb for P in poses]
    return m, obj, PosedViews(np.stack(poses), [K] * len(poses), lambda i: images[i])


@pytest.mark.parametrize("turned", [False, True])
def test_the_views_turn_over_a_part_the_field_fitted_upside_down(pulley_scene, turned):
    """A pulley fitted flange up (turned over) is turned back by the views; fitted right, it is
    left alone. The margin lets every result be compared (the ideal field tells the two apart)."""
    from fitngp.fitting.ideal import IdealDensity
    from fitngp.fitting.optimise import _flips_from_views
    from fitngp.fitting.results import FitResult

    m, obj, views = pulley_scene
    T = obj.base_T_obj.copy()
    if turned:
        T = T @ np.diag([1.0, -1.0, -1.0, 1.0])
    T[:3, 3] += [0.0003, -0.0002, 0.0]     # the fit's position is never exact
    assert (m.symmetry.rotation_error_deg(T[:3, :3], obj.base_T_obj[:3, :3]) > 170) is turned
    r = FitResult(name="pulley_alu_1", model="pulley_alu", model_index=0, base_T_obj=T.copy(), fitness=0.5,
                  margin=0.1, symmetry=m.symmetry)
    field = IdealDensity([m.mesh], [obj.base_T_obj], table_z=0.0)
    report: dict = {}
    out = _flips_from_views(field, views, [r], [m], FitConfig(views_flip_margin=1.0), report)
    entry = report["flip_from_views"]["pulley_alu_1"]
    assert entry["switched"] is turned, entry
    assert entry["scores"][0]["views"] >= 3
    assert m.symmetry.rotation_error_deg(out[0].base_T_obj[:3, :3], obj.base_T_obj[:3, :3]) < 1.0
    assert np.allclose(out[0].base_T_obj[:3, 3], T[:3, 3])
    # the turned pose scores worse in the views than the right one, whichever was fitted
    s = entry["scores"][0]
    assert (s["turned_score"] < s["score"]) is turned


def test_the_label_image_marks_another_part_in_front_as_a_full_ray_cast_does(scene, models, views):
    """The facet labels of a crop, with another fitted part lying across it, agree with labels made
    from every ray's hit points (the distances to both parts compared along each ray)."""
    from fitngp.fitting.spin_views import _Scorer

    obj = next(o for o in scene.objects if o.name == "m8x30_hex_bolt_1")
    m = models[obj.model]
    # a nut lying on the bolt's head, between the head and the cameras that look at it most
    T_nut = obj.base_T_obj.copy()
    T_nut[:3, 3] += obj.base_T_obj[:3, :3] @ np.array([0.0, 0.0, 0.004]) + np.array([0.0, 0.0, 0.009])
    nut = models["m8_nut"].mesh
    sc = _Scorer(views, m, obj.base_T_obj, FitConfig(), [(nut, T_nut)])
    assert sc.views
    seen_other = 0
    for v in sc.views:
        lab = sc._label_image(v, obj.base_T_obj).ravel()
        T = obj.base_T_obj
        om = (v.origins_m - T[:3, 3]) @ T[:3, :3]
        dm = v.dirs_m @ T[:3, :3]
        locs, ray, tri = m.mesh.ray.intersects_location(om, dm, multiple_hits=False)
        want = np.full(len(om), sc.n_labels - 1)
        t_model = np.full(len(om), np.inf)
        t_model[ray] = np.linalg.norm(locs - om[ray], axis=1)
        want[ray] = sc.labels[tri]
        want[v.other_t < t_model] = sc.n_labels - 2
        assert np.mean(lab == want) > 0.999
        seen_other += int(np.sum(want == sc.n_labels - 2))
    assert seen_other > 100   # the nut does lie in front in some views
