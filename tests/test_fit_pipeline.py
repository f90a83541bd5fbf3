"""The fit end to end on a small table: the paper's view proposals, results files, overlays, the CLI."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from fitngp.camera import Intrinsics
from fitngp.dataset import DatasetWriter
from fitngp.fitting.catalogue import load_catalogue
from fitngp.fitting.config import FitConfig
from fitngp.fitting.ideal import IdealDensity
from fitngp.fitting.optimise import fit_objects
from fitngp.fitting.overlay import silhouette_mask
from fitngp.fitting.proposals import MaskFileSegmenter, propose_from_view
from fitngp.fitting.results import write_bop_csv, write_poses_json
from fitngp.geometry import invert, look_at, make_T

torch.set_num_threads(1)  # see test_fit_core.py
ROOT = Path(__file__).resolve().parents[1]
K = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240, (0.02, -0.01, 0.0, 0.0, 0.0))


@pytest.fixture(scope="module")
def table():
    """Two nuts and a bolt on the table at z = 0, a top-down camera, truth depth and instance masks."""
    cat = load_catalogue(ROOT / "config" / "objects" / "m8.yaml")
    nut, bolt = cat.models[0], cat.models[1]
    import trimesh

    # a bolt lies on its side, as it rests: on its head's edge and its thread's end (its axis 5.7° up)
    rest = trimesh.poses.compute_stable_poses(bolt.mesh, n_samples=1, threshold=0.0)[0][0]
    lying = make_T(Rotation.from_euler("z", 25, degrees=True).as_matrix(), [0.445, -0.03, 0.0]) @ rest
    objs = [(nut, make_T(Rotation.from_euler("z", 17, degrees=True).as_matrix(), [0.43, 0.01, 0.0034])),
            (nut, make_T(Rotation.from_euler("xz", [180, 41], degrees=True).as_matrix(), [0.465, -0.012, 0.0034])),
            (bolt, lying)]
    cam = look_at(np.array([0.45, 0.0, 0.16]), np.array([0.45, 0.0, 0.0]), (1.0, 0.0, 0.0))
    world = [m.mesh.copy().apply_transform(T) for m, T in objs]
    depth = np.full((K.height, K.width), np.inf, np.float32)
    labels = np.zeros((K.height, K.width), np.uint16)
    import cv2

    v, u = np.mgrid[0:K.height, 0:K.width]
    pix = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)[:, None, :]
    xy = cv2.undistortPoints(pix, K.K, np.asarray(K.dist)).reshape(-1, 2)
    dirs_c = np.concatenate([xy, np.ones((len(xy), 1))], 1)
    dirs = dirs_c @ cam[:3, :3].T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    for k, wm in enumerate(world):
        loc, ray, _ = wm.ray.intersects_location(np.tile(cam[:3, 3], (len(dirs), 1)), dirs, multiple_hits=False)
        z = (loc - cam[:3, 3]) @ cam[:3, 2]
        d = depth.reshape(-1)
        closer = z < d[ray]
        d[ray[closer]] = z[closer]
        labels.reshape(-1)[ray[closer]] = k + 1
    ideal = IdealDensity([m.mesh for m, _ in objs], [T for _, T in objs])
    return cat, objs, cam, depth, labels, ideal


def test_view_proposals_and_fit(table, tmp_path):
    cat, objs, cam, depth, labels, ideal = table
    import cv2

    cv2.imwrite(str(tmp_path / "mask.png"), labels)
    masks = MaskFileSegmenter(tmp_path / "mask.png").segment(np.zeros((K.height, K.width, 3), np.uint8))
    props = propose_from_view(depth, masks, K, cam)
    assert len(props) == 3
    for p, (_, T) in zip(props, objs):
        # the centre of the visible (top) surface: right in x, y; above the centre in z
        assert np.linalg.norm(p.centre[:2] - T[:2, 3]) < 0.003
        assert 0 < p.centre[2] - T[2, 3] < 0.0075
    results = fit_objects(ideal, cat, props, FitConfig())
    assert sorted(r.model for r in results) == ["m8_nut", "m8_nut", "m8x25_hex_bolt"]
    for m, T in objs:
        r = min(results, key=lambda r: np.linalg.norm(r.base_T_obj[:3, 3] - T[:3, 3]))
        assert r.model == m.name
        assert np.linalg.norm(r.base_T_obj[:3, 3] - T[:3, 3]) < 3e-4
        assert m.symmetry.rotation_error_deg(r.base_T_obj[:3, :3], T[:3, :3]) < 1.5

    # poses.json exactly as docs/DESIGN.md, BOP CSV in the camera frame
    write_poses_json(tmp_path / "poses.json", results)
    doc = json.loads((tmp_path / "poses.json").read_text())
    assert doc["frame"] == "base" and doc["units"] == "m"
    o = doc["objects"][0]
    assert set(o) == {"name", "model", "base_T_obj", "position_m", "quaternion_xyzw", "fitness", "margin",
                      "symmetry", "spin_observable", "spin_from"}
    assert o["spin_observable"] is True  # a nut's hex faces show its spin in the ideal density
    assert o["spin_from"] == "field"  # no views were given
    T = np.asarray(o["base_T_obj"])
    from fitngp.geometry import from_xyz_quat

    assert np.allclose(from_xyz_quat([*o["position_m"], *o["quaternion_xyzw"]]), T, atol=1e-6)
    assert o["symmetry"] in ("dihedral:6", "cyclic:6")
    write_bop_csv(tmp_path / "bop.csv", results, cam, scene_id=1, im_id=0)
    lines = (tmp_path / "bop.csv").read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time" and len(lines) == 4
    f = lines[1].split(",")
    R = np.array(f[4].split(), float).reshape(3, 3)
    t = np.array(f[5].split(), float) / 1000
    r0 = results[0]
    assert np.allclose(make_T(R, t), invert(cam) @ r0.canonical_T, atol=1e-5)


def test_overlay_covers_the_objects(table):
    _, objs, cam, _, labels, _ = table
    for k, (m, T) in enumerate(objs):
        sil = silhouette_mask(np.asarray(m.mesh.vertices), np.asarray(m.mesh.faces), T, cam, K)
        truth = labels == k + 1
        # the other objects may hide a little of it; the silhouette is the unoccluded shape
        inter = (sil & truth).sum()
        assert inter / truth.sum() > 0.97 and inter / sil.sum() > 0.85


def test_cli_fit_writes_results_and_prints_errors(table, tmp_path, monkeypatch, capsys):
    cat, objs, cam, _, labels, ideal = table
    from fitngp.cli import fit as fit_command

    ds = tmp_path / "scan"
    w = DatasetWriter(ds, K)
    for i, eye in enumerate([[0.45, 0.0, 0.16], [0.55, 0.05, 0.14], [0.35, -0.05, 0.14]]):
        c = look_at(np.array(eye), np.array([0.45, 0.0, 0.0]), (1.0, 0.0, 0.0))
        w.add(np.full((K.height, K.width, 3), 90, np.uint8), c, i)
    truth = {"scene": "t", "table_z": 0.0, "objects": [
        {"name": f"o{k}", "model": m.name, "base_T_obj": T.tolist(), "symmetry": m.symmetry.name}
        for k, (m, T) in enumerate(objs)]}
    (ds / "truth.json").write_text(json.dumps(truth))
    cfg = tmp_path / "cell.yaml"
    cfg.write_text("extends: " + str(ROOT / "config" / "sim.yaml") + "\nfit:\n  search_half_xy_m: 0.06\n"
                   "  search_height_m: 0.03\n  overlay_views: 2\n")
    monkeypatch.setattr(fit_command, "_field", lambda args, cfg, dataset, out: ideal)
    from fitngp.cli import main

    out = tmp_path / "out"
    rc = main(["fit", str(ds), "--config", str(cfg), "--objects", str(ROOT / "config" / "objects" / "m8.yaml"),
               "--out", str(out), "--field", "unused", "--truth", str(ds / "truth.json")])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "truth: 3/3 found, 0 wrong model, 0 phantoms" in printed
    doc = json.loads((out / "poses.json").read_text())
    assert len(doc["objects"]) == 3
    for o in doc["objects"]:
        assert o["error"]["translation_mm"] < 0.3 and o["error"]["rotation_deg"] < 1.5, (o, printed)
    assert (out / "poses_bop.csv").is_file() and len(list(out.glob("overlay_*.png"))) >= 2
    from fitngp.io import read_image

    img = read_image(sorted(out.glob("overlay_*.png"))[0])
    magenta = (img[..., 0] > 150) & (img[..., 1] < 100) & (img[..., 2] > 150)
    assert magenta.sum() > 500
    # a bad catalogue: one clear message, exit code 2
    bad = tmp_path / "bad.yaml"
    bad.write_text("objects:\n  - name: nut\n    mesh: nowhere.ply\n    units: mm\n    symmetry: dihedral:6\n")
    rc = main(["fit", str(ds), "--config", str(cfg), "--objects", str(bad), "--out", str(out), "--field", "x"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "bad.yaml:3: objects[0: nut].mesh:" in err and "no such mesh" in err


def test_an_unknown_object_is_reported_not_forced():
    """A 20 × 20 × 10 mm block is no M8 part: its cluster stays unexplained, nothing is fitted."""
    from fitngp.fitting.fitness import band_offsets, beta_length
    from fitngp.fitting.models import model_from_mesh
    from fitngp.fitting.proposals import propose_from_density

    block = model_from_mesh(trimesh.creation.box((0.02, 0.02, 0.01)), "block", "dihedral:4")
    ideal = IdealDensity([block.mesh], [make_T(np.eye(3), [0.45, 0.0, 0.005])])
    cfg = FitConfig()
    props, _ = propose_from_density(ideal, [0.42, -0.03, 0.0], [0.48, 0.03, 0.03], 0.0, beta_len=beta_length(cfg))
    assert len(props) == 1
    cat = load_catalogue(ROOT / "config" / "objects" / "m8.yaml")
    report: dict = {}
    assert fit_objects(ideal, cat, props, cfg, report=report) == []
    (u,) = report["unexplained"]
    # a nut fits inside it (fitness ~0.7), but leaves the block's matter about it unexplained
    assert "clutter" in u["why"]
    # without the clutter, the volume check withdraws it: it explains a fifth of the cluster
    report = {}
    assert fit_objects(ideal, cat, props, replace(cfg, clutter_weight=0.0), report=report) == []
    (u,) = report["unexplained"]
    assert "mm³" in u["why"]
    # the ablation switch: without normal samples the fitness is the surface term alone, and a
    # nut buried in the block scores as well as a nut in the open (the paper's 43 mm failure)
    offs, w = band_offsets(FitConfig(use_normal_samples=False))
    assert offs.tolist() == [0.0] and w.tolist() == [1.0]
    from fitngp.fitting.fitness import fitness_direct

    nut = cat.models[0]
    buried = make_T(np.eye(3), [0.45, 0.0, 0.005])
    assert fitness_direct(ideal, nut, buried, FitConfig(use_normal_samples=False))[0] > 0.99
    assert fitness_direct(ideal, nut, buried, cfg)[0] < 0.9


def test_a_thin_part_in_its_blurred_cluster_is_kept_with_the_volume_blur():
    """A trained field blurs a 2 mm washer's surfaces, so its cluster holds ~3x the washer's
    volume (the realistic suite's M10 washer: 1321 against 455 mm³). Against the bare volume that
    reads as an unknown object and the washer is withdrawn; with the surface grown by
    ``fit.volume_blur_m`` it is kept, and a block three times the blurred washer still is not."""
    from fitngp.fitting.models import model_from_mesh
    from fitngp.fitting.proposals import Proposal

    washer = model_from_mesh(trimesh.creation.annulus(0.00525, 0.010, 0.002), "m10_washer", "revolution_flip")
    T = make_T(np.eye(3), [0.45, 0.0, 0.001])
    ideal = IdealDensity([washer.mesh], [T], table_z=0.0)
    cfg = replace(FitConfig(), min_coverage=0.0, spin_refine=False)

    def fit_at(volume_mm3: float, c: FitConfig):
        prop = Proposal(centre=np.array([0.4502, -0.0001, 0.001]), extent=np.array([0.022, 0.022, 0.004]),
                        volume_mm3=volume_mm3)
        report: dict = {}
        return fit_objects(ideal, [washer], [prop], c, table_z=0.0, report=report), report

    blurred = 3.0 * washer.volume_mm3
    gone, report = fit_at(blurred, replace(cfg, volume_blur_m=0.0))
    assert gone == [] and "mm³" in report["unexplained"][0]["why"]
    kept, _ = fit_at(blurred, replace(cfg, volume_blur_m=0.0005))
    assert len(kept) == 1 and np.linalg.norm(kept[0].base_T_obj[:3, 3] - T[:3, 3]) < 0.0005
    grown = washer.volume_mm3 + 0.5 * washer.area_mm2
    gone, report = fit_at(3.0 * grown, replace(cfg, volume_blur_m=0.0005))
    assert gone == [] and "volume_blur_m" in report["unexplained"][0]["why"]


def test_cli_fit_searches_where_the_cameras_look_with_no_config(table, tmp_path, monkeypatch, capsys):
    """A dataset from elsewhere: its table 0.9 m from the cell's scan centre, no --config. The
    search box comes from the data (the cameras' look point), so its objects are found."""
    cat, objs, _, _, _, _ = table
    from fitngp.cli import fit as fit_command
    from fitngp.cli import main

    shift = np.array([-0.75, 0.5, 0.0])
    moved = [(m, make_T(T[:3, :3], T[:3, 3] + shift)) for m, T in objs]
    ds = tmp_path / "elsewhere"
    w = DatasetWriter(ds, K)
    for i, eye in enumerate([[0.45, 0.0, 0.16], [0.55, 0.05, 0.14], [0.35, -0.05, 0.14]]):
        c = look_at(np.array(eye) + shift, np.array([0.45, 0.0, 0.0]) + shift, (1.0, 0.0, 0.0))
        w.add(np.full((K.height, K.width, 3), 90, np.uint8), c, i)
    truth = {"scene": "t", "table_z": 0.0, "objects": [
        {"name": f"o{k}", "model": m.name, "base_T_obj": T.tolist(), "symmetry": m.symmetry.name}
        for k, (m, T) in enumerate(moved)]}
    (ds / "truth.json").write_text(json.dumps(truth))
    ideal = IdealDensity([m.mesh for m, _ in moved], [T for _, T in moved])
    monkeypatch.setattr(fit_command, "_field", lambda args, cfg, dataset, out: ideal)
    out = tmp_path / "out"
    rc = main(["fit", str(ds), "--objects", str(ROOT / "config" / "objects" / "m8.yaml"), "--out", str(out),
               "--field", "unused", "--truth", str(ds / "truth.json")])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "truth: 3/3 found, 0 wrong model, 0 phantoms" in printed
    box = json.loads((out / "fit_report.json").read_text())["search_box"]
    assert box[0][0] < -0.3 < box[1][0] and box[0][1] < 0.5 < box[1][1]


def test_fit_steps_argument_is_checked(capsys):
    from fitngp.cli import main

    with pytest.raises(SystemExit) as e:
        main(["fit", "x", "--out", "y", "--steps", "0"])
    assert e.value.code == 2 and "--steps" in capsys.readouterr().err


@pytest.mark.slow  # two whole fits (~1 min on 2 cores)
def test_a_catalogue_in_arbitrary_cad_frames_fits_the_same_poses(table, tmp_path):
    """The same meshes exported in other frames (origin 30-50 mm off the part, the symmetry axis
    along the file's x, given as `axis`) fit to the same poses, reported in those files' frames."""
    from fitngp.fitting.fitness import beta_length
    from fitngp.fitting.proposals import propose_from_density

    cat, objs, _, _, _, ideal = table
    cfg = FitConfig()
    props, _ = propose_from_density(ideal, np.array([0.38, -0.07, 0.0]), np.array([0.52, 0.07, 0.03]), 0.0,
                                    voxel=cfg.proposal_voxel_m, beta_len=beta_length(cfg))
    assert len(props) == 3
    entries, G = [], {}
    for k, m in enumerate(cat.models):
        # the file's frame: the model's axis (z) along the file's x, the origin well off the part
        R = Rotation.from_euler("yx", [90, 25 * k], degrees=True).as_matrix()
        G[m.name] = make_T(R, [0.03 + 0.01 * k, -0.04, 0.05])
        mesh = m.mesh.copy().apply_transform(G[m.name]).apply_scale(1000.0)
        mesh.export(tmp_path / f"{m.name}.ply")
        axis = G[m.name][:3, 2].round(12).tolist()
        entries.append(f"  - name: {m.name}\n    mesh: {m.name}.ply\n    units: mm\n"
                       f"    symmetry: {m.symmetry.name}\n    axis: {axis}\n")
    (tmp_path / "cad.yaml").write_text("objects:\n" + "".join(entries))
    cad = load_catalogue(tmp_path / "cad.yaml")
    assert all(abs(np.linalg.norm(trimesh.load(tmp_path / f"{m.name}.ply").bounds.mean(0))) > 25 for m in cat.models)
    canon = fit_objects(ideal, cat, props, cfg)
    moved = fit_objects(ideal, cad, props, cfg)
    write_poses_json(tmp_path / "poses.json", moved, {m.name: m for m in cad.models})
    reported = json.loads((tmp_path / "poses.json").read_text())["objects"]
    assert sorted(r.model for r in moved) == sorted(r.model for r in canon) == sorted(m.name for m, _ in objs)
    for m, T_true in objs:
        a = min(canon, key=lambda r: np.linalg.norm(r.base_T_obj[:3, 3] - T_true[:3, 3]))
        b_file = np.asarray(min(reported, key=lambda o: np.linalg.norm(
            (np.asarray(o["base_T_file"]) @ G[o["model"]])[:3, 3] - T_true[:3, 3]))["base_T_file"])
        # the pose of the CAD file, carried back into the shipped mesh's frame, is the canonical fit's
        b = b_file @ G[m.name]
        assert np.linalg.norm(b[:3, 3] - a.base_T_obj[:3, 3]) < 1e-4
        assert m.symmetry.rotation_error_deg(b[:3, :3], a.base_T_obj[:3, :3]) < 0.5
        # and both are the truth
        assert np.linalg.norm(b[:3, 3] - T_true[:3, 3]) < 3e-4
        assert m.symmetry.rotation_error_deg(b[:3, :3], T_true[:3, :3]) < 1.5
