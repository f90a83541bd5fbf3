"""The radiance field end to end on a tiny analytic scene (reduced config, CPU, a few seconds).

Smoke: the real training loop runs, the loss falls, density grows at a known surface and stays
low in known free space; the outputs on disk load back; stop / resume; the pose guardrail.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from fitngp.dataset import DatasetError, load_dataset
from fitngp.fitting.config import FieldConfig
from fitngp.fitting.density import DensityField
from fitngp.fitting.field import Field, load_field, train_field, train_local_field
from fitngp.fitting.field.synthetic import BOX_MAX, BOX_MIN, SPHERE_C, SPHERE_R, write_scene


def tiny_config(**kw) -> FieldConfig:
    base = dict(device="cpu", threads=1, budget_s=600.0, max_steps=160, half_extent_xy=0.06, height=0.04,
                voxel_schedule=(0.004, 0.002), schedule_at=(0.0, 0.4), downscale=1, batch_rays=768,
                table_texel=0.002, eval_every_s=1e9, eval_every_steps=0, eval_downscale=1, warmup_steps=40,
                occupancy_every=16, local_fields=False,
                holdout_every=6)
    base.update(kw)
    return replace(FieldConfig(), **base)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    torch.set_num_threads(1)
    return write_scene(tmp_path_factory.mktemp("scene") / "ds", n_views=14, width=64, height=48)


@pytest.fixture(scope="module")
def trained(scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("field")
    events = []
    # the tiny scene's poses are exact: pose refinement is exercised by its own tests below
    field, report = train_field(load_dataset(scene), tiny_config(refine_poses=False), out, progress=events.append)
    return field, report, out, events


@pytest.mark.slow
def test_smoke_loss_falls_surface_dense_free_space_empty(trained):
    field, report, out, events = trained
    assert report["steps"] == 160 and report["stopped_by"] == "max_steps"
    losses = [e.loss for e in events if e.phase == "global"]
    assert np.mean(losses[-3:]) < 0.5 * np.mean(losses[:2])
    # opacity of 8 mm vertical segments: across the sphere's and the box's top surfaces, and in
    # free space well away from the objects
    def seg_opacity(centre, half=0.004, n=81):
        z = np.linspace(centre[2] + half, centre[2] - half, n)
        p = np.stack([np.full(n, centre[0]), np.full(n, centre[1]), z], 1)
        s = field.density(torch.tensor(p, dtype=torch.float32)).numpy()
        return 1 - np.exp(-s.sum() * (2 * half / (n - 1)))

    surfaces = [SPHERE_C + np.array([0, 0, SPHERE_R]),
                np.array([(BOX_MIN[0] + BOX_MAX[0]) / 2, (BOX_MIN[1] + BOX_MAX[1]) / 2, BOX_MAX[2]])]
    free = [np.array(p) for p in ([0.42, 0.03, 0.03], [0.48, -0.04, 0.03], [0.42, -0.045, 0.015])]
    op_surface = [seg_opacity(c) for c in surfaces]
    op_free = [seg_opacity(c) for c in free]
    assert min(op_surface) > 0.8, (op_surface, op_free)
    assert max(op_free) < 0.2, (op_surface, op_free)
    assert report["held_out_psnr"] is not None and report["held_out_psnr"] > 15
    assert report["occupied_fraction"] < 0.75  # empty space was pruned (the rest: unseen, inside, fog)


@pytest.mark.slow
def test_field_is_a_density_field_and_checks_input(trained):
    field = trained[0]
    assert isinstance(field, DensityField)
    pts = torch.rand(1000, 3) * 0.1 + torch.tensor([0.4, -0.05, 0.0])
    s = field.density(pts)
    assert s.shape == (1000,) and s.dtype == torch.float32 and bool((s >= 0).all())
    assert float(field.density(torch.tensor([[0.45, 0.0, -0.01], [5.0, 5.0, 5.0]])).abs().max()) == 0.0
    from fitngp.errors import InputError

    with pytest.raises(InputError, match=r"\(N, 3\)"):
        field.density(torch.zeros(4, 2))


@pytest.mark.slow
def test_outputs_on_disk_and_reload(trained, scene):
    field, report, out, _ = trained
    for name in ("field.pt", "field.json", "transforms_refined.json", "pose_corrections.json", "report.json"):
        assert (out / name).is_file(), name
    corr = json.loads((out / "pose_corrections.json").read_text())
    assert len(corr["frames"]) == 14 and {"translation_mm", "rotation_deg"} <= set(corr["frames"][0])
    # the refined transforms.json is a loadable dataset whose images resolve
    refined = load_dataset(out / "transforms_refined.json")
    assert len(refined) == 14
    again = load_field(out)
    pts = torch.rand(500, 3) * 0.1 + torch.tensor([0.4, -0.05, 0.0])
    assert torch.allclose(again.density(pts), field.density(pts), rtol=1e-5, atol=1e-3)
    assert report["camera_error_before"]["translation_mm_median"] < 1e-6  # the tiny scene has exact poses
    assert report["camera_error_after"]["translation_mm_median"] < 1e-3  # float32 round trip


@pytest.mark.slow
def test_render_bake_and_mesh(trained, scene, tmp_path):
    field = trained[0]
    ds = load_dataset(scene)
    truth = json.loads((scene / "truth.json").read_text())
    i = 3
    r = field.render(np.asarray(truth["cameras"][i]["base_T_cam"]), ds.frames[i].intrinsics)
    assert r["rgb"].shape == (48, 64, 3) and r["depth"].shape == (48, 64) and r["opacity"].shape == (48, 64)
    true_depth = np.load(scene / "truth" / f"depth_{i:04d}.npy")
    ok = np.isfinite(r["depth"]) & np.isfinite(true_depth)
    assert ok.mean() > 0.1  # the pixels whose rays end inside the 12 cm box
    assert np.median(np.abs(r["depth"][ok] - true_depth[ok])) < 0.004  # table + objects, coarse field
    baked = field.bake([0.42, -0.05, 0.0], [0.50, 0.05, 0.03], 0.002)
    assert baked.sigma.shape == (41, 51, 16)
    assert baked.sigma.max() > 100
    info = field.export_mesh(tmp_path / "m.ply", voxel=0.002)
    assert info["faces"] > 10 and (tmp_path / "m.ply").read_bytes().startswith(b"ply\n")


@pytest.mark.slow
def test_local_field_composite(trained, scene):
    field, report, out, _ = trained
    ds = load_dataset(scene)
    lo = np.array([0.43, -0.04, 0.0])
    hi = np.array([0.47, 0.0, 0.035])
    lm, rep = train_local_field(ds, lo, hi, tiny_config(local_voxel=0.001), poses=field.refined_poses,
                                init_from=field.model, budget_s=600, max_steps=30)
    assert rep["steps"] == 30 and rep["rays"] > 100 and lm.voxel == pytest.approx(0.001)
    comp = Field(field.model, [lm])
    inside = torch.tensor([[0.45, -0.02, 0.02]])
    outside = torch.tensor([[0.48, 0.03, 0.01]])
    with torch.no_grad():
        expect = float(lm.sigma(inside.to(lm.device)))
    assert float(comp.density(inside)) == pytest.approx(expect, rel=1e-5)
    assert float(comp.density(outside)) == pytest.approx(float(field.density(outside)), rel=1e-5)


@pytest.mark.slow
def test_stop_then_resume(scene, tmp_path):
    ds = load_dataset(scene)
    calls = {"n": 0}

    def stop_after_some():
        calls["n"] += 1
        return calls["n"] > 12

    _, rep = train_field(ds, tiny_config(max_steps=40), tmp_path, should_stop=stop_after_some)
    assert rep["stopped_by"] == "stopped" and rep["steps"] == 12
    _, rep2 = train_field(ds, tiny_config(max_steps=40), tmp_path, resume=True)
    assert rep2["steps"] == 40 and rep2["stopped_by"] == "max_steps"
    assert any(e["event"] == "resumed" for e in rep2["pose_refinement"]["events"])


@pytest.mark.slow
def test_diverging_pose_refinement_is_rolled_back(tmp_path):
    ds_dir = write_scene(tmp_path / "ds", n_views=14, width=64, height=48, pose_error_mm=1.0, pose_error_deg=0.1)
    ds = load_dataset(ds_dir)
    cfg = tiny_config(max_steps=100, lr_pose_translation=0.5, lr_pose_rotation=2.0, pose_start=0.3,
                      per_frame_lr_scale=1.0, eval_every_steps=10, max_pose_translation=0.01, max_pose_rotation_deg=2.0)
    field, rep = train_field(ds, cfg, tmp_path / "out")
    pr = rep["pose_refinement"]
    assert pr["rollbacks"] >= 1, pr
    assert any(e["event"] == "pose_rollback" for e in pr["events"])
    # after the rollback the corrections are small again (the wild ones were thrown away)
    assert rep["camera_error_after"]["translation_mm_median"] < 5.0
    assert rep["held_out_psnr"] > 15


def test_bad_input(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        load_dataset(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "transforms.json").write_text('{"frames": []}')
    with pytest.raises(DatasetError, match="no images"):
        load_dataset(tmp_path / "empty")
    from fitngp.cli import main

    assert main(["field", "train", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")]) == 2
    assert main(["field", "render", str(tmp_path / "nofield"), "--out", str(tmp_path / "r")]) == 2


def test_box_that_sees_nothing_is_a_clear_error(scene, tmp_path):
    with pytest.raises(DatasetError, match="no pixel"):
        train_field(load_dataset(scene), tiny_config(), tmp_path, region=([5.0, 5.0, 0.0], [5.1, 5.1, 0.05]))


@pytest.mark.slow
def test_the_wall_clock_cap_does_not_change_a_field_that_reaches_its_steps(scene, tmp_path, monkeypatch):
    """Same seed, same steps: the same field, whether the cap is far or just within reach. The
    machine's clock is made slow to start (100 s before the first step, as a busy machine loading
    its images) and then 0.05 s a reading: under a cap just above the whole run, a schedule that
    followed the clock (resolution, pose windows) would jump ahead at once and change the field;
    the steps alone must decide it."""
    import types

    import fitngp.fitting.field.train as train_mod

    clock = {"t": 0.0, "calls": 0}

    def fast() -> float:
        clock["calls"] += 1
        clock["t"] += 100.0 if clock["calls"] == 2 else 0.05
        return clock["t"]

    monkeypatch.setattr(train_mod, "time", types.SimpleNamespace(perf_counter=fast))
    cfg = tiny_config(max_steps=80, warmup_steps=16)
    _, far = train_field(load_dataset(scene), replace(cfg, budget_s=1e9), tmp_path / "far")
    cap = far["elapsed_s"] * 1.05
    clock.update(t=0.0, calls=0)
    _, near = train_field(load_dataset(scene), replace(cfg, budget_s=cap), tmp_path / "near")
    assert far["steps"] == near["steps"] == 80 and near["stopped_by"] == "max_steps"
    a = torch.load(tmp_path / "far" / "field.pt", weights_only=False)["model"]["state"]
    b = torch.load(tmp_path / "near" / "field.pt", weights_only=False)["model"]["state"]
    assert a["voxel"] == b["voxel"] and a["state"].keys() == b["state"].keys()
    for k in a["state"]:
        assert torch.equal(a["state"][k], b["state"][k]), k


def test_the_early_pruning_clears_free_space_before_the_warm_up_ends_and_keeps_the_surfaces(scene, tmp_path,
                                                                                              monkeypatch):
    """Until the first pruning every cell is occupied and a step marches every ray through the
    whole box. The lenient pruning at ``early_prune_step`` (half the threshold) must prune most of
    the free space at once, cut the samples per ray, and keep the cells where the known surfaces
    are; with it off nothing is pruned before ``warmup_steps``."""
    import fitngp.fitting.field.train as train_mod

    seen: dict[str, list] = {}
    orig = train_mod._Trainer.train_step

    def step(self, *a, **k):
        out = orig(self, *a, **k)
        surf = [SPHERE_C + np.array([0, 0, SPHERE_R]),
                np.array([(BOX_MIN[0] + BOX_MAX[0]) / 2, (BOX_MIN[1] + BOX_MAX[1]) / 2, BOX_MAX[2]])]
        m = self.model
        xs, ys, zs = m.cell_centres_axes()
        cells = [m.occupancy[int((xs - p[0]).abs().argmin()), int((ys - p[1]).abs().argmin()),
                             int((zs - p[2]).abs().argmin())] for p in surf]
        seen.setdefault(self.cfg.early_prune_step, []).append(
            (self.step, self.occupied, self.samples_per_ray, all(bool(c) for c in cells)))
        return out

    monkeypatch.setattr(train_mod._Trainer, "train_step", step)
    for early in (0, 10):
        cfg = tiny_config(max_steps=30, warmup_steps=30, early_prune_step=early, refine_poses=False)
        train_field(load_dataset(scene), cfg, tmp_path / f"early{early}")
    off, on = seen[0], seen[10]
    assert all(occ == 1.0 for _s, occ, _n, _c in off)          # nothing pruned before the warm-up's end
    before = [n for s, _o, n, _c in on if s < 10]
    # (the tiny scene's free space clears more slowly than a scan's: by its next update, step 16)
    after = [(occ, n, kept) for s, occ, n, kept in on if s >= 18]
    assert all(occ == 1.0 for s, occ, _n, _c in on if s < 10)
    assert after and all(occ < 0.5 for occ, _n, _k in after), after
    assert np.mean([n for _o, n, _k in after]) < 0.6 * np.mean(before)
    assert all(kept for _o, _n, kept in after)                  # the surfaces' cells stay occupied


def test_the_fields_torch_threads_are_its_own(scene, tmp_path):
    """field.threads holds while the field trains; the process gets its thread count back after it,
    so the fit that follows in the same job uses its cores (it ran on the field's one thread)."""
    ds = load_dataset(scene)
    torch.set_num_threads(2)
    try:
        seen = []
        train_field(ds, tiny_config(max_steps=20, threads=1), tmp_path,
                    progress=lambda p: seen.append(torch.get_num_threads()))
        assert seen and set(seen) == {1}
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(1)
