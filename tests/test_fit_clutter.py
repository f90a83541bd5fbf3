"""The clutter of a pose (fitting/clutter.py): the matter about a model that it does not explain, and
the selection that ranks by fitness minus clutter."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import trimesh

from fitngp.fitting.clutter import clutter, clutter_points
from fitngp.fitting.config import FitConfig
from fitngp.fitting.ideal import IdealDensity
from fitngp.fitting.models import model_from_mesh
from fitngp.fitting.results import Candidate, select
from fitngp.geometry import make_T


def _models():
    block = model_from_mesh(trimesh.creation.box((30.0, 30.0, 12.0)), "block", "none", units_to_m=1e-3)
    cube = model_from_mesh(trimesh.creation.box((6.0, 6.0, 4.0)), "cube", "none", units_to_m=1e-3)
    return block, cube


def test_the_shell_points_lie_outside_the_model_within_its_grown_box():
    _block, cube = _models()
    P = clutter_points(cube, 0.002, 0.001)
    assert len(P) > 300
    assert not cube.mesh.contains(P).any()
    half = np.array([3.0, 3.0, 2.0]) * 1e-3
    assert np.all(np.abs(P) <= half + 0.002 + 1e-9)
    # more than the gap outside the box (to within the surface sampling: ~0.1 mm)
    assert np.all(np.linalg.norm(np.maximum(np.abs(P) - half, 0), axis=1) > 0.001 - 1.5e-4)
    assert clutter_points(cube, 0.002, 0.001) is P                    # cached on the model


def test_a_small_model_sunk_into_a_bigger_part_has_clutter_and_the_part_itself_none():
    block, cube = _models()
    T = make_T(np.eye(3), np.array([0.4, 0.0, 0.006]))     # the block on the table (z = 0)
    field = IdealDensity([block.mesh], [T], table_z=0.0)
    cfg = FitConfig()
    poses = np.stack([T, make_T(np.eye(3), np.array([0.4, 0.0, 0.009])),   # the cube inside the block's top
                      make_T(np.eye(3), np.array([0.45, 0.0, 0.002]))])    # the cube alone on the empty table
    u = clutter(field, [block, cube], np.array([0, 1, 1]), poses, cfg, floor_z=0.0006)
    assert u[0] < 0.05, u          # the block explains all the matter about it (the table is left out)
    assert u[1] > 0.5, u           # the block's matter fills the shell about the sunk cube
    assert u[2] < 0.05, u          # nothing about the cube on the empty table


def test_the_selection_ranks_by_fitness_minus_clutter_and_still_needs_the_fitness():
    block, cube = _models()
    at = make_T(np.eye(3), np.array([0.4, 0.0, 0.006]))
    sunk = Candidate(1, at.copy(), 0.52, 0, cube, clutter=0.17)    # r1's M3 nut inside the M6 bolt
    right = Candidate(0, at.copy(), 0.46, 0, block, clutter=0.01)
    names = ["block", "cube"]
    by_fitness, _ = select([sunk, right], names, [None, None], 0.3, 0.002, 5.0, 0.5)
    assert [r.model for r in by_fitness] == ["cube"]
    ranked, _ = select([sunk, right], names, [None, None], 0.3, 0.002, 5.0, 0.5, clutter_weight=1.0)
    assert [r.model for r in ranked] == ["block"]
    assert abs(ranked[0].margin - ((0.46 - 0.01) - (0.52 - 0.17))) < 1e-9
    # a clean score does not let a candidate under min_fitness in
    weak = Candidate(0, at.copy(), 0.25, 0, block, clutter=0.0)
    none, left = select([weak, sunk], names, [None, None], 0.3, 0.002, 5.0, 0.5, clutter_weight=1.0)
    assert [r.model for r in none] == ["cube"] and not left
    # a candidate in matter it does not explain is not accepted, however fit
    cluttered, left = select([sunk], names, [None, None], 0.3, 0.002, 5.0, 0.5, clutter_weight=1.0, max_clutter=0.12)
    assert not cluttered and [c.model.name for c in left] == ["cube"]


def test_a_part_beside_an_accepted_one_is_not_charged_with_its_matter():
    """A cube pressed against a block: the block's side fills part of the cube's shell. Once the
    block is accepted, the cube's clutter counts only the matter the block does not explain."""
    from fitngp.fitting.clutter import clutter_beside

    block, cube = _models()
    Tb = make_T(np.eye(3), np.array([0.4, 0.0, 0.006]))
    Tc = make_T(np.eye(3), np.array([0.4 + 0.015 + 0.003, 0.0, 0.002]))    # its side on the block's
    field = IdealDensity([block.mesh, cube.mesh], [Tb, Tc], table_z=0.0)
    cfg = FitConfig()
    (alone,) = clutter(field, [cube], np.array([0]), Tc[None], cfg, floor_z=0.0006)
    assert alone > cfg.max_clutter, alone
    assert clutter_beside(field, cube, Tc, [(block, Tb)], cfg, 0.0006) < 0.02
    # a neighbour that is not there explains nothing
    away = make_T(np.eye(3), np.array([0.3, 0.0, 0.006]))
    assert abs(clutter_beside(field, cube, Tc, [(block, away)], cfg, 0.0006) - alone) < 1e-6


def test_the_selection_counts_clutter_again_beside_the_parts_it_accepted():
    """A brick pressed against a block: refused for the block's matter, then accepted beside it.
    A cube a hundredth of the block's volume is no part beside it (a nut on a bracket's face)."""
    from fitngp.fitting.clutter import clutter as clutter_of
    from fitngp.fitting.optimise import _select_beside

    block, cube = _models()
    brick = model_from_mesh(trimesh.creation.box((14.0, 14.0, 8.0)), "brick", "none", units_to_m=1e-3)
    names = ["block", "brick", "cube"]
    cfg = FitConfig()
    Tb = make_T(np.eye(3), np.array([0.4, 0.0, 0.006]))
    for k, (m, Tc) in enumerate([(brick, make_T(np.eye(3), np.array([0.422, 0.0, 0.004]))),
                                 (cube, make_T(np.eye(3), np.array([0.418, 0.0, 0.002])))]):
        field = IdealDensity([block.mesh, m.mesh], [Tb, Tc], table_z=0.0)
        u = clutter_of(field, [block, m], np.array([0, 1]), np.stack([Tb, Tc]), cfg, floor_z=0.0006)
        cands = [Candidate(0, Tb, 0.9, 0, block, hypothesis=0, clutter=float(u[0])),
                 Candidate(k + 1, Tc, 0.8, 0, m, hypothesis=1, clutter=float(u[1]))]
        first, left = select(cands, names, [None] * 3, cfg.min_fitness, cfg.nms_translation_m,
                             cfg.nms_rotation_deg, cfg.nms_overlap, cfg.clutter_weight, cfg.max_clutter)
        assert [r.model for r in first] == ["block"]          # refused for the block's matter
        again, left = _select_beside(field, cands, first, left, names, [None] * 3, cfg, 0.0006)
        if m is brick:
            assert sorted(r.model for r in again) == ["block", "brick"] and not left
            assert cands[1].clutter < 0.02
        else:
            assert [r.model for r in again] == ["block"]


def test_a_small_model_needs_a_higher_fitness_to_be_accepted():
    """An M3 nut (6.5 mm) covers few voxels: a speck, or a feature of a bigger part, fits it nearly as
    well as a nut does. Under ``fit.small_model_m`` a model needs ``fit.small_min_fitness``; a larger
    model (every M8 part: 15.9 mm and up) keeps ``fit.min_fitness``."""
    from fitngp.fitting.catalogue import load_catalogue
    from fitngp.fitting.config import FitConfig
    from fitngp.fitting.results import Candidate, select
    from fitngp.geometry import make_T
    from fitngp.resources import config_dir

    by = {m.name: m for m in load_catalogue(config_dir() / "realistic" / "catalogue.yaml", n_points=64).models}
    nut, washer = by["m3_nut"], by["m6_washer"]
    cfg = FitConfig()
    assert nut.diameter < cfg.small_model_m < washer.diameter
    names, counts = ["m3_nut", "m6_washer"], [None, None]

    def accepted(fit_nut, fit_washer, small=(cfg.small_model_m, cfg.small_min_fitness)):
        cands = [Candidate(0, make_T(np.eye(3), [0.40, 0.0, 0.001]), fit_nut, 0, nut),
                 Candidate(1, make_T(np.eye(3), [0.45, 0.0, 0.001]), fit_washer, 1, washer)]
        res, _ = select(cands, names, counts, cfg.min_fitness, 0.005, 10.0, cfg.nms_overlap, small=small)
        return sorted(r.model for r in res)

    assert accepted(0.40, 0.40) == ["m6_washer"]                 # the nut's 0.40 is a speck's
    assert accepted(0.50, 0.40) == ["m3_nut", "m6_washer"]
    assert accepted(0.40, 0.40, small=(0.0, 0.0)) == ["m3_nut", "m6_washer"]   # the rule off
    assert accepted(0.25, 0.25) == []                            # min_fitness for everyone


def _bar_scene():
    """A 60 × 5 × 5 mm bar on the table (a hex key, a zip tie) and a cube a catalogue knows."""
    block, cube = _models()
    bar = model_from_mesh(trimesh.creation.box((60.0, 5.0, 5.0)), "bar", "none", units_to_m=1e-3)
    T_bar = make_T(np.eye(3), np.array([0.4, 0.0, 0.0025]))
    T_cube = make_T(np.eye(3), np.array([0.45, 0.05, 0.002]))
    field = IdealDensity([bar.mesh, cube.mesh], [T_bar, T_cube], table_z=0.0)
    return field, bar, cube, T_bar, T_cube


def test_a_part_on_one_end_of_something_longer_explains_little_of_its_cluster():
    from fitngp.fitting.clutter import cluster_coverage

    field, bar, cube, T_bar, T_cube = _bar_scene()
    cfg = FitConfig()
    ext_bar, ext_cube = np.array([0.062, 0.007, 0.007]), np.array([0.008, 0.008, 0.006])
    on_end = make_T(np.eye(3), np.array([0.4 - 0.027, 0.0, 0.002]))      # the cube over the bar's end
    low = cluster_coverage(field, T_bar[:3, 3], ext_bar, [(cube, on_end)], cfg, 0.0015)
    assert low is not None and low < 0.2, low                 # 6 of 60 mm, the gap on each side
    assert cluster_coverage(field, T_bar[:3, 3], ext_bar, [(bar, T_bar)], cfg, 0.0015) > 0.95
    assert cluster_coverage(field, T_cube[:3, 3], ext_cube, [(cube, T_cube)], cfg, 0.0015) > 0.95
    # a neighbour's part counts too; an empty box has nothing to explain
    both = [(cube, on_end), (bar, T_bar)]
    assert cluster_coverage(field, T_bar[:3, 3], ext_bar, both, cfg, 0.0015) > 0.95
    assert cluster_coverage(field, np.array([0.3, 0.05, 0.003]), ext_cube, both, cfg, 0.0015) is None


def test_the_fit_withdraws_parts_that_explain_too_little_of_their_cluster():
    from types import SimpleNamespace

    from fitngp.fitting.optimise import _withdraw_uncovered

    field, bar, cube, T_bar, T_cube = _bar_scene()
    cfg = FitConfig()
    on_end = make_T(np.eye(3), np.array([0.4 - 0.027, 0.0, 0.002]))
    cands = [Candidate(1, on_end, 0.6, 0, cube, hypothesis=0), Candidate(1, T_cube, 0.7, 1, cube, hypothesis=1)]
    results, _ = select(cands, ["bar", "cube"], [None, None], cfg.min_fitness, cfg.nms_translation_m,
                        cfg.nms_rotation_deg, cfg.nms_overlap)
    assert len(results) == 2
    centres = np.stack([T_bar[:3, 3], T_cube[:3, 3]])
    extents = np.array([[0.062, 0.007, 0.007], [0.008, 0.008, 0.006]])
    props = [SimpleNamespace(centre=c, extent=e) for c, e in zip(centres, extents)]
    kept, gone = _withdraw_uncovered(field, results, props, centres, extents, [bar, cube], cfg, 0.0015)
    assert [r.proposal for r in kept] == [1]                  # the cube alone on the table stays
    assert [g["proposal"] for g in gone] == [0]
    assert "fit.min_coverage" in gone[0]["why"] and "cube" in gone[0]["why"]
    from dataclasses import replace
    kept, gone = _withdraw_uncovered(field, results, props, centres, extents, [bar, cube],
                                     replace(cfg, min_coverage=0.05), 0.0015)
    assert len(kept) == 2 and not gone


def test_a_plate_counts_the_matter_beside_it_not_the_blur_over_its_faces():
    """The field thickens a thin plate's top face by 2-3 mm (a 1 mm steel shim reads 3.5 mm): a plate
    (its oriented box under fit.clutter_thin_m thick) counts no clutter over its outline, only
    beside it, however its frame is turned; a plate sunk into a larger block still has clutter."""
    from scipy.spatial.transform import Rotation

    cfg = FitConfig()
    plate = model_from_mesh(trimesh.creation.box((40.0, 24.0, 1.0)), "plate", "none", units_to_m=1e-3)
    R = Rotation.from_euler("xyz", [30.0, -20.0, 50.0], degrees=True).as_matrix()
    turned = trimesh.creation.box((40.0, 24.0, 1.0))
    turned.apply_transform(make_T(R, np.zeros(3)))
    tilted = model_from_mesh(turned, "plate_turned", "cyclic:2", axis=R[:, 0], units_to_m=1e-3)
    for m in (plate, tilted):
        P = clutter_points(m, cfg.clutter_margin_m, cfg.clutter_gap_m, thin=cfg.clutter_thin_m)
        assert len(P) > 100
        # in the plate's own axes: every point lies beyond its outline, none over or under it
        from trimesh.bounds import oriented_bounds

        to_box, size = oriented_bounds(m.solid)
        Q = P.astype(float) @ to_box[:3, :3].T + to_box[:3, 3]
        ax = int(np.argmin(size))
        o = [i for i in range(3) if i != ax]
        assert np.all(np.any(np.abs(Q[:, o]) > np.asarray(size)[o] / 2, axis=1))
    # thicker parts keep their whole shell
    _block, cube = _models()
    assert len(clutter_points(cube, 0.002, 0.001, thin=cfg.clutter_thin_m)) == len(clutter_points(cube, 0.002, 0.001))
    # fog 1-3 mm over the plate (its top face blurred upwards) is not clutter; a block around it is
    T = make_T(np.eye(3), np.array([0.4, 0.0, 0.0005]))
    fog = trimesh.creation.box((37.0, 21.0, 2.5))   # within the outline, as on the suite (beside: 0.03)
    fog.apply_translation([0.0, 0.0, 1.75])
    fog.apply_scale(1e-3)
    blur = IdealDensity([plate.mesh, fog], [T, T], table_z=0.0)
    big = trimesh.creation.box((60.0, 44.0, 6.0))
    big.apply_translation([0.0, 0.0, 2.5])
    big.apply_scale(1e-3)
    sunk = IdealDensity([big], [T], table_z=0.0)
    floor = cfg.table_clearance_m
    blurred = clutter(blur, [plate], np.array([0]), T[None], cfg, floor)[0]
    whole = clutter(blur, [plate], np.array([0]), T[None], replace(cfg, clutter_thin_m=0.0), floor)[0]
    in_block = clutter(sunk, [plate], np.array([0]), T[None], cfg, floor)[0]
    assert blurred < 0.02 < cfg.max_clutter < whole
    assert in_block > 3 * cfg.max_clutter


def test_a_plate_explains_the_fog_over_its_outline_but_a_block_does_not():
    """For fit.min_coverage a plate's matter is also what lies over its outline: the field fogs a
    bright face up to 15 mm (the realistic suite's 8 mm aluminium base plate explained 53-64 % of
    its cluster without it). A block of the plate's outline under the same fog is withdrawn, as is
    the plate where the rule is off (fit.clutter_plate_ratio 0)."""
    from fitngp.fitting.clutter import cluster_coverage

    cfg = FitConfig()
    plate = model_from_mesh(trimesh.creation.box((100.0, 60.0, 8.0)), "plate", "none", units_to_m=1e-3)
    block = model_from_mesh(trimesh.creation.box((100.0, 60.0, 25.0)), "block", "none", units_to_m=1e-3)
    fog = trimesh.creation.box((0.090, 0.050, 0.010))                 # 2-12 mm over the plate's top face
    T = make_T(np.eye(3), np.array([0.4, 0.0, 0.004]))
    T_fog = make_T(np.eye(3), np.array([0.4, 0.0, 0.015]))
    field = IdealDensity([plate.mesh, fog], [T, T_fog], table_z=0.0)
    box = np.array([0.104, 0.064, 0.024])
    centre = np.array([0.4, 0.0, 0.012])
    floor = cfg.table_clearance_m
    on = cluster_coverage(field, centre, box, [(plate, T)], cfg, floor)
    off = cluster_coverage(field, centre, box, [(plate, T)], replace(cfg, clutter_plate_ratio=0.0), floor)
    assert off < cfg.min_coverage < 0.95 < on
    # a thick part is no plate: the same fog over a block (its top under the fog) stays unexplained
    T_block = make_T(np.eye(3), [0.4, 0.0, 0.0125])
    T_fog[2, 3] = 0.0325
    blocky = IdealDensity([block.mesh, fog], [T_block, T_fog], table_z=0.0)
    box2, centre2 = np.array([0.104, 0.064, 0.042]), np.array([0.4, 0.0, 0.021])
    both = cluster_coverage(blocky, centre2, box2, [(block, T_block)], cfg, floor)
    assert both < 0.85     # the block's 150 cm³ of 195: the fog's 45 cm³ counts against it


def test_a_large_flat_part_is_a_plate_for_the_clutter_but_a_washer_is_not():
    """fit.clutter_plate_ratio: an 8 mm plate, 80 × 150 mm, counts no clutter over its outline (the
    field thickens a bright face and fills its holes); a 20 × 2 mm washer keeps its whole shell."""
    cfg = FitConfig()
    plate = model_from_mesh(trimesh.creation.box((150.0, 80.0, 8.0)), "plate", "none", units_to_m=1e-3)
    washer = model_from_mesh(trimesh.creation.annulus(3.2, 10.0, 2.0), "washer", "revolution_flip",
                             units_to_m=1e-3)
    rule = (cfg.clutter_plate_ratio, cfg.clutter_plate_min_m)
    P = clutter_points(plate, cfg.clutter_margin_m, cfg.clutter_gap_m, thin=cfg.clutter_thin_m, plate=rule)
    assert len(P) > 100 and np.all((np.abs(P[:, 0]) > 0.075) | (np.abs(P[:, 1]) > 0.040))
    whole = clutter_points(plate, cfg.clutter_margin_m, cfg.clutter_gap_m, thin=cfg.clutter_thin_m)
    assert np.mean((np.abs(whole[:, 0]) < 0.075) & (np.abs(whole[:, 1]) < 0.040)) > 0.5
    W = clutter_points(washer, cfg.clutter_margin_m, cfg.clutter_gap_m, thin=cfg.clutter_thin_m, plate=rule)
    assert np.array_equal(W, clutter_points(washer, cfg.clutter_margin_m, cfg.clutter_gap_m,
                                            thin=cfg.clutter_thin_m))
