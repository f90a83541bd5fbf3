"""The realistic suite: part families, meshes in their CAD frames, the catalogue's canonical frames,
the scenes (distractors, touching neighbours, the world beyond the mat)."""

from pathlib import Path

import numpy as np
import pytest
import trimesh

from fitngp.errors import InputError
from fitngp.fitting.catalogue import load_catalogue
from fitngp.sim import suite

CAT = suite.SUITE_DIR / "catalogue.yaml"


def test_families_sizes_and_shipped_files_match_the_generator():
    assert len(suite.MODELS) >= 12 and len(suite.FAMILIES) >= 4
    sizes = [float(np.max(suite.build_model(n).extents)) for n in suite.MODELS]
    assert min(sizes) <= 7.0 and max(sizes) >= 140.0  # 5 mm … 15 cm
    for n in suite.MODELS:
        shipped = trimesh.load(suite.SUITE_DIR / "meshes" / f"{n}.ply", force="mesh")
        assert np.allclose(shipped.bounds, suite.model_file_mesh(n).bounds, atol=1e-4), n


def test_catalogue_loads_every_mesh_in_its_source_frame():
    """No mesh is re-centred by hand: the files are off-origin and tilted; the catalogue finds each
    model's canonical frame, and it agrees with the generator's (axis, and centre for symmetric parts)."""
    cat = load_catalogue(CAT, n_points=400)
    assert len(cat) == len(suite.MODELS)
    for e in cat.entries:
        raw = trimesh.load(e.mesh_path, force="mesh")
        assert np.linalg.norm(raw.bounds.mean(axis=0)) > 5.0, f"{e.model.name}: the file is not off-origin"
        F = e.model.file_T_model
        G = suite.cad_frame(e.model.name)
        G[:3, 3] /= 1000.0
        d = np.linalg.inv(G) @ F
        # the model's mesh is centred in its own frame
        assert np.abs(e.model.mesh.bounds.mean(axis=0)).max() < 0.01 * e.model.diameter + 1e-3
        if e.model.symmetry.kind != "none":
            want = np.asarray(suite.SYMMETRY_AXES.get(e.model.name, (0.0, 0.0, 1.0)))
            assert d[:3, 2] @ want > 0.9999, f"{e.model.name}: axis"
            assert np.linalg.norm(d[:3, 3]) < 1.2e-3, f"{e.model.name}: centre"
        else:  # however the file turns it, the model's box is as tight as in the generator's frame
            square = (raw.vertices / 1000 - G[:3, 3]) @ G[:3, :3]
            assert np.prod(e.model.extents) <= 1.02 * np.prod(np.ptp(square, axis=0)), f"{e.model.name}: box"
        # reported in the file's frame: the file pose carries the model's mesh back onto the file's
        base_T_obj = np.eye(4)
        base_T_obj[:3, 3] = [0.4, 0.1, 0.02]
        base_T_file = cat.file_pose(e.model.name, base_T_obj)
        v = np.c_[e.model.mesh.vertices, np.ones(len(e.model.mesh.vertices))]
        in_file = (np.linalg.inv(base_T_file) @ base_T_obj @ v.T).T[:, :3]
        assert np.allclose(np.sort(in_file, axis=0), np.sort(raw.vertices / 1000, axis=0), atol=1e-7)


def test_no_part_declared_without_symmetry_looks_the_same_turned_half_about_its_box_axes():
    """A part the catalogue calls asymmetric must not be the same part turned half about an axis
    of its box: the scoring would count the half-turn as 180° of error that no image can see (the
    shim's slot and hole lie on its long axis: it is cyclic:2 about that axis)."""
    from scipy.spatial import cKDTree
    from trimesh.bounds import oriented_bounds

    from fitngp.fitting.models import sample_surface

    for m in load_catalogue(CAT, n_points=400).models:
        # the 99th percentile of the distances, not their mean: a hole or a slot is a small part of
        # the surface (the shim's: a mean 1.04 × the sampling's own against 2.1 × at this percentile)
        to_box, _ = oriented_bounds(m.mesh)
        local = np.asarray(sample_surface(m.mesh, 6000, seed=1, check_normals=False)[0], float) @ to_box[:3, :3].T
        local += to_box[:3, 3]
        tree = cKDTree(local)
        other = np.asarray(sample_surface(m.mesh, 6000, seed=2, check_normals=False)[0], float)
        noise = float(np.percentile(tree.query(other @ to_box[:3, :3].T + to_box[:3, 3])[0], 99))
        same = [float(np.percentile(tree.query(local @ (2.0 * np.outer(a, a) - np.eye(3)).T)[0], 99)) <= 1.25 * noise
                for a in np.eye(3)]   # the half-turn about each axis of its box
        if m.symmetry.kind == "none":
            assert not any(same), f"{m.name}: the same turned half about an axis of its box, declared none"
        if m.name == "shim_plate":
            assert m.symmetry.name == "cyclic:2" and sum(same) == 1


def test_catalogue_errors_name_the_file_and_field(tmp_path):
    mesh = tmp_path / "m.ply"
    mesh.write_bytes((suite.SUITE_DIR / "meshes" / "m6_washer.ply").read_bytes())
    for body, field, words in [
        ("symmetry: round-ish\n", "symmetry", "symmetry"),
        ("symmetry: revolution_flip\n    axis: [0, 0]\n", "axis", "direction"),
        ("symmetry: none\n    axis: [0, 0, 1]\n", "axis", "no symmetry axis"),
        ("symmetry: revolution_flip\n    axis: [0, 0, 1]\n", "symmetry", "not revolution_flip-symmetric"),
    ]:
        p = tmp_path / "cat.yaml"
        p.write_text(f"objects:\n  - name: w\n    mesh: m.ply\n    units: mm\n    {body}")
        with pytest.raises(InputError) as e:
            load_catalogue(p, n_points=200)
        assert str(p) in str(e.value) and f".{field}:" in str(e.value) and words in str(e.value), str(e.value)
    p = tmp_path / "cat.yaml"
    p.write_text("objects:\n  - name: w\n    mesh: nowhere.ply\n    units: mm\n    symmetry: none\n")
    with pytest.raises(InputError, match="nowhere.ply"):
        load_catalogue(p)


def test_suite_scenes():
    from fitngp.sim.scene import load_scene

    touching = 0
    assert len(suite.SCENES) >= 6
    for path in suite.suite_scenes():
        s = load_scene(path)
        assert 6 <= len(s.objects) <= 12 and 2 <= len(s.distractors) <= 4, s.name
        assert s.world is not None
        fams = {suite.family_of(o.model) for o in s.objects}
        assert len(fams) >= 2, s.name
        for o in s.objects:  # resting on the mat, in the file's frame
            v = o.world_mesh().vertices
            assert abs(v[:, 2].min() - s.table_z) < 1e-6
        from shapely.geometry import MultiPoint

        fps = [MultiPoint(o.world_mesh().vertices[:, :2]).convex_hull for o in s.objects]
        gaps = [fps[i].distance(fps[j]) for i in range(len(fps)) for j in range(i + 1, len(fps))]
        touching += min(gaps) < 3e-4
        truth = s.as_truth()
        assert len(truth["objects"]) == len(s.objects) and len(truth["distractors"]) == len(s.distractors)
    assert touching >= 2


def test_scene_file_errors(tmp_path):
    from fitngp.sim.scene import load_scene_file

    p = tmp_path / "s.yaml"
    p.write_text(f"objects:\n  - model: w\n    mesh: {Path(suite.SUITE_DIR / 'meshes' / 'm6_washer.ply')}\n"
                 "    units: mm\n    symmetry: none\n    touch: nobody\n")
    with pytest.raises(InputError, match="touch"):
        load_scene_file(p)
    p.write_text("world: {wall: 3}\n")
    with pytest.raises(InputError, match=r"s.yaml:1: world.wall: unknown key"):
        load_scene_file(p)
