"""Simulated datasets: images with believed poses, ground truth on disk as docs/dev/CONTRACTS.md says."""

from __future__ import annotations

import json
import time

import numpy as np

from fitngp.dataset import load_dataset
from fitngp.geometry import make_T
from fitngp.sim.config import RenderConfig
from fitngp.sim.render import Renderer
from fitngp.sim.scene import load_scene
from fitngp.sim.truth import hemisphere_look_at_poses, load_truth, read_truth_view, render_dataset
from fitngp.sim.world import sim_intrinsics


def test_hemisphere_poses_look_at_the_centre():
    c = np.array([0.45, 0.0, 0.0])
    poses = hemisphere_look_at_poses(c, 0.3, 20)
    assert len(poses) == 20
    el = []
    for T in poses:
        np.testing.assert_allclose(np.linalg.norm(T[:3, 3] - c), 0.3, atol=1e-12)
        z = T[:3, 2]
        np.testing.assert_allclose(T[:3, 3] + z * 0.3, c, atol=1e-9)  # optical axis through the centre
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        el.append(np.degrees(np.arcsin((T[2, 3] - c[2]) / 0.3)))
    assert 35 <= min(el) < 40 and 80 < max(el) <= 85


def test_render_dataset_writes_images_believed_poses_and_truth(tmp_path):
    scene = load_scene("default")
    K = sim_intrinsics(160, 120)
    true = hemisphere_look_at_poses((0.45, 0.0, 0.0), 0.3, 20)
    off = make_T(np.eye(3), [0.002, -0.001, 0.0])
    believed = [T @ off for T in true]
    t0 = time.perf_counter()
    out = render_dataset(scene, true, tmp_path / "ds", K, believed_poses=believed, seed=3)
    elapsed = time.perf_counter() - t0
    assert elapsed < 20  # a few seconds on an idle core (20 views at 160×120)
    ds = load_dataset(out)
    assert len(ds) == 20 and ds.frames[0].intrinsics == K
    np.testing.assert_allclose(ds.poses(), np.stack(believed), atol=1e-12)
    assert ds.image(0).shape == (120, 160, 3)
    truth = load_truth(out)
    assert truth["scene"] == "default" and truth["table_z"] == 0.0
    assert [o["name"] for o in truth["objects"]] == [o.name for o in scene.objects]
    for o, so in zip(truth["objects"], scene.objects):
        np.testing.assert_array_equal(o["base_T_obj"], so.base_T_obj)
        assert o["symmetry"] == so.symmetry and o["model"] == so.model
    assert [c["view_index"] for c in truth["cameras"]] == list(range(20))
    np.testing.assert_allclose(truth["cameras"][5]["base_T_cam"], true[5], atol=1e-12)
    depth, mask = read_truth_view(out, 5)
    assert depth.dtype == np.float32 and mask.dtype == np.uint16 and mask.shape == (120, 160)
    ref = Renderer(scene, RenderConfig()).render(true[5], K)
    np.testing.assert_array_equal(depth, ref.depth)
    np.testing.assert_array_equal(mask, ref.mask)
    assert set(np.unique(mask)) <= set(range(len(scene.objects) + 1)) and mask.max() > 0
    # the image is the noisy TRUE view, reproducible from the seed
    again = render_dataset(scene, true[:1], tmp_path / "ds2", K, seed=3)
    np.testing.assert_array_equal(load_dataset(again).image(0), ds.image(0))
    raw = json.loads((out / "truth.json").read_text())
    assert set(raw) >= {"scene", "objects", "cameras", "table_z", "sim"}


def test_render_dataset_in_worker_processes_gives_the_same_files(tmp_path):
    scene = load_scene("default")
    K = sim_intrinsics(96, 72)
    poses = hemisphere_look_at_poses((0.45, 0.0, 0.0), 0.3, 4)
    a = render_dataset(scene, poses, tmp_path / "a", K, seed=1)
    b = render_dataset(scene, poses, tmp_path / "b", K, seed=1, workers=2)
    da, db = load_dataset(a), load_dataset(b)
    for i in range(4):
        np.testing.assert_array_equal(da.image(i), db.image(i))
        np.testing.assert_array_equal(read_truth_view(a, i)[0], read_truth_view(b, i)[0])
    assert load_truth(a)["cameras"][3]["view_index"] == 3 == load_truth(b)["cameras"][3]["view_index"]
