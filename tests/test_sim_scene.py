"""Scenes: built-in sets, resting poses on the table, no overlaps, determinism, scene-file errors."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from shapely.geometry import MultiPoint, Point

from fitngp.errors import InputError
from fitngp.sim.scene import load_scene, random_scene, scene_names

M8 = {"m8_nut", "m8x25_hex_bolt", "m8x30_hex_bolt", "m8x25_socket_screw"}


def _check_physical(scene, clearance=0.003):
    shapes = []
    for o in scene.objects:
        v = o.world_mesh().vertices
        assert abs(v[:, 2].min() - scene.table_z) < 1e-9, o.name            # touches the table
        # stable: the centre of mass projects inside the support polygon
        support = v[v[:, 2] < scene.table_z + 1e-6]
        com = o.world_mesh().center_mass
        hull = MultiPoint(support[:, :2]).convex_hull
        assert hull.buffer(1e-7).contains(Point(com[:2])), o.name
        shapes.append(MultiPoint(v[:, :2]).convex_hull)
    for i in range(len(shapes)):
        for j in range(i):
            assert shapes[i].distance(shapes[j]) >= clearance - 1e-9, (scene.objects[i].name, scene.objects[j].name)


def test_builtin_scenes():
    names = scene_names()
    assert {"default", "m8_1", "m8_2", "m8_3", "m8_4", "mixed"} <= set(names)
    total = 0
    for n in ["m8_1", "m8_2", "m8_3", "m8_4"]:
        s = load_scene(n)
        assert s.name == n
        assert {o.model for o in s.objects} == M8
        total += len(s.objects)
        _check_physical(s)
    assert total == 43
    d = load_scene("default")
    assert 4 <= len(d.objects) <= 6 and {o.model for o in d.objects} <= M8
    c = np.array([0.45, 0.0])
    for o in d.objects:
        assert np.linalg.norm(o.base_T_obj[:2, 3] - c) < 0.06
    _check_physical(d)
    mixed = load_scene("mixed")
    models = [o.model for o in mixed.objects]
    assert models.count("m8_washer") >= 2 and "box" in models and "can" in models
    box = mixed.object("box_1")
    assert abs(box.base_T_obj[2, 3] - 0.02) < 1e-9      # lying flat on its 70 × 100 face
    assert any(m in models for m in ("m8x25_hex_bolt", "m8x30_hex_bolt"))
    _check_physical(mixed)
    # names unique, symmetry from the contract, metal parts glint
    assert len({o.name for o in mixed.objects}) == len(mixed.objects)
    washer = next(o for o in mixed.objects if o.model == "m8_washer")
    assert washer.symmetry == "revolution_flip" and washer.material == "metal"


def test_scenes_are_deterministic():
    a, b = load_scene("m8_2"), load_scene("m8_2")
    for oa, ob in zip(a.objects, b.objects):
        assert oa.name == ob.name
        np.testing.assert_array_equal(oa.base_T_obj, ob.base_T_obj)
    r1 = random_scene({"m8_nut": 3, "m8x30_hex_bolt": 2}, seed=5)
    r2 = random_scene({"m8_nut": 3, "m8x30_hex_bolt": 2}, seed=5)
    r3 = random_scene({"m8_nut": 3, "m8x30_hex_bolt": 2}, seed=6)
    np.testing.assert_array_equal(r1.objects[0].base_T_obj, r2.objects[0].base_T_obj)
    assert not np.allclose(r1.objects[0].base_T_obj, r3.objects[0].base_T_obj)
    _check_physical(r1)


def test_resting_poses_include_standing_and_lying():
    s = random_scene({"m8x25_hex_bolt": 12, "m8_nut": 12}, seed=3, radius=0.15)
    axes_z = {o.model: [] for o in s.objects}
    for o in s.objects:
        axes_z[o.model].append(abs(o.base_T_obj[2, 2]))  # |z of the model axis|
    assert any(z < 0.5 for z in axes_z["m8x25_hex_bolt"])     # a bolt lying (tilted on its head)
    assert any(z > 0.999 for z in axes_z["m8_nut"])           # a nut lying flat


def test_scene_file_explicit_and_custom_mesh(tmp_path):
    trimesh.creation.box((20, 30, 10)).export(tmp_path / "block.stl")
    f = tmp_path / "s.yaml"
    f.write_text(
        "name: mine\ntable_z: 0.01\nseed: 4\nobjects:\n"
        "  - model: m8_nut\n    name: nut_a\n    xy: [0.45, 0.02]\n    yaw_deg: 30\n    rest: 0\n"
        "  - model: block\n    mesh: block.stl\n    units: mm\n    symmetry: dihedral:2\n    material: matte\n"
        "random: {m8x25_socket_screw: 2}\n", encoding="utf-8")
    s = load_scene(f)
    assert s.name == "mine" and len(s.objects) == 4 and s.table_z == 0.01
    nut = s.object("nut_a")
    np.testing.assert_allclose(nut.base_T_obj[:2, 3], [0.45, 0.02], atol=1e-12)
    assert abs(nut.base_T_obj[2, 3] - (0.01 + 0.0034)) < 1e-9   # flat: centre 3.4 mm above the table
    block = s.object("block_1")
    np.testing.assert_allclose(sorted(block.mesh.extents), [0.01, 0.02, 0.03], atol=1e-12)
    assert block.symmetry == "dihedral:2" and block.material == "matte"
    _check_physical(s)


@pytest.mark.parametrize("text,match", [
    ("objects:\n  - model: m8_nut\n    colour_x: 1\n", r"s\.yaml:3: objects\.0\.colour_x: unknown key"),
    ("objects:\n  - model: m9_nut\n", r"s\.yaml:2: objects\.0\.model: unknown part 'm9_nut'"),
    ("objects:\n  - model: m8_nut\n    xy: [0.4]\n", r"s\.yaml:3: objects\.0\.xy: expected a list of 2 numbers"),
    ("random: {m8_nut: many}\n", r"s\.yaml:1: random\.m8_nut: expected a count"),
    ("radius: big\n", r"s\.yaml:1: radius: expected a number"),
    ("objects:\n  - model: x\n    mesh: nothere.stl\n    units: mm\n    symmetry: none\n",
     r"s\.yaml:3: objects\.0\.mesh: .*nothere\.stl: mesh file not found"),
    ("objects:\n  - model: x\n    mesh: nothere.stl\n", r"objects\.0\.units: a mesh needs 'units'"),
    ("objects:\n  - model: m8_nut\n    symmetry: hexagonal\n", r"objects\.0\.symmetry: .*not a symmetry"),
    ("objects:\n  - model: m8_nut\n    rest: 999\n", r"objects\[0\]\.rest: 999 is out of range"),
    ("objects:\n  - model: m8_nut\n    xy: [0.45, 0]\n  - model: m8_nut\n    xy: [0.451, 0]\n",
     r"objects\[1\]\.xy: .*overlaps"),
    ("random: {m8_nut: 200}\nradius: 0.01\n", r"could not place 200 objects"),
    ("objects: [1, 2\n", r"s\.yaml:\d+: \(syntax\): not valid YAML"),
    ("- just a list\n", r"s\.yaml:1: \(top level\)"),
])
def test_bad_scene_files_name_file_line_and_key(tmp_path, text, match):
    f = tmp_path / "s.yaml"
    f.write_text(text, encoding="utf-8")
    with pytest.raises(InputError, match=match):
        load_scene(f)


def test_unknown_scene_name_and_missing_file(tmp_path):
    with pytest.raises(InputError, match=r"unknown scene 'nope'.*default.*m8_1"):
        load_scene("nope")
    with pytest.raises(InputError, match=r"gone\.yaml: scene file not found"):
        load_scene(tmp_path / "gone.yaml")


def test_sim_imports_no_torch_textual_or_calibration():
    import subprocess
    import sys

    code = ("import sys, fitngp.sim.scene, fitngp.sim.render, fitngp.sim.truth, fitngp.sim.camera, "
            "fitngp.sim.parts; bad = [m for m in ('torch', 'textual', 'fitngp.calibration', 'fitngp.tui', "
            "'fitngp.fitting', 'fitngp.cell') if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_benchmark_scenes_are_the_measured_ones():
    """The m8_1..m8_4 scenes come from the procedural meshes and trimesh's stable poses, so a new
    manifold3d or trimesh can quietly turn them into other scenes (manifold3d 4.0 moved 11 of the 43
    objects by 0.2-1.8 mm): the stored benchmark results would then no longer be comparable with
    new runs. Compared as placed geometry, so a pose that differs by a symmetry of the part (as
    trimesh 5's stable poses do for some parts) is the same scene."""
    import json
    from pathlib import Path

    from scipy.spatial import cKDTree

    stored = json.loads((Path(__file__).parent / "data" / "benchmark_scenes.json").read_text())
    for name in ["m8_1", "m8_2", "m8_3", "m8_4"]:
        objs = load_scene(name).objects
        assert [o.name for o in objs] == [s["name"] for s in stored[name]], name
        for o, s in zip(objs, stored[name]):
            was = o.mesh.copy().apply_transform(np.asarray(s["base_T_obj"])).vertices
            moved_mm = 1000 * cKDTree(was).query(o.world_mesh().vertices)[0].max()
            assert moved_mm < 0.05, (
                f"scene {name} object {o.name}: a vertex moved {moved_mm:.2f} mm from the scene in "
                "tests/data/benchmark_scenes.json: a dependency (manifold3d, trimesh?) changed the "
                "simulated scenes; pin it (pyproject.toml) or rerun the benchmark and regenerate the file")
