"""Training while the scan runs (fitting/field/stream.py) on the tiny analytic scene.

The intake reveals the dataset's views one at a time, one more at each look, as a scan would:
the trainer must start on the first few, take every later one into its ray table, keep to its
pacing (no more than ``stream_lead`` of the steps before the last view), and a late view whose
pose is off must get it refined.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from test_field_train import tiny_config

from fitngp.dataset import Dataset, load_dataset
from fitngp.fitting.field import train_field
from fitngp.fitting.field.stream import ScanFeed, step_cap
from fitngp.fitting.field.synthetic import write_scene


class Revealer:
    """A dataset revealed one view per look (after ``start`` views), in the order ``order``, but
    listed as the scan's writer lists them (by view index, so a new view may come first);
    closed when all are in."""

    def __init__(self, ds: Dataset, start: int, order: list[int] | None = None):
        self.ds, self.k, self.looks = ds, start, 0
        self.order = list(range(len(ds))) if order is None else order

    def poll(self) -> Dataset:
        self.looks += 1
        if self.looks > 1:
            self.k = min(len(self.ds), self.k + 1)
        shown = sorted(self.order[:self.k])
        return Dataset(self.ds.root, [self.ds.frames[i] for i in shown], self.ds.meta)

    def finished(self) -> bool:
        return self.k >= len(self.ds)


def _intake(ds: Dataset, start: int, order: list[int] | None = None):
    from fitngp.fitting.field.stream import ViewIntake

    r = Revealer(ds, start, order)
    return ViewIntake(r.poll, len(ds), r.finished), r


@pytest.mark.slow
def test_the_streaming_trainer_sees_every_view_and_keeps_its_pacing(tmp_path):
    torch.set_num_threads(1)
    ds = load_dataset(write_scene(tmp_path / "ds", n_views=14, width=64, height=48))
    cfg = tiny_config(max_steps=120, refine_poses=False, stream_min_views=4, stream_poll_steps=5, stream_lead=0.75)
    # the scan visits the views in another order than their indices (as the planner does)
    order = list(np.random.default_rng(5).permutation(len(ds)))
    intake, _ = _intake(ds, 4, order)
    field, rep = train_field(ds, cfg, tmp_path / "stream", intake=intake)
    _, ref = train_field(ds, cfg, tmp_path / "after")
    # the field's poses are the dataset's, frame for frame, in the dataset's order (no refinement)
    assert field.refined_poses.shape == ds.poses().shape
    assert np.allclose(field.refined_poses, ds.poses(), atol=1e-5)
    st = rep["stream"]
    assert st["views_at_start"] == 4 and st["landed"][-1][1] == len(ds) == st["expected"]
    # every training view's rays are in the table: as many as the field trained after the scan
    assert rep["train_rays"] == ref["train_rays"] and rep["train_frames"] == ref["train_frames"]
    assert rep["held_out_frames"] == ref["held_out_frames"]
    assert rep["steps"] == 120 and rep["stopped_by"] == "max_steps"
    # pacing: each view landed while the trainer was within its allowance for the views before
    for (step, _n), (_, before) in zip(st["landed"][1:], st["landed"]):
        assert step <= step_cap(120, 0.75, before, len(ds)) + cfg.stream_poll_steps
    last_step = st["landed"][-1][0]
    assert last_step <= 0.75 * 120
    # the field is as good as one trained after the scan
    assert rep["held_out_psnr"] > ref["held_out_psnr"] - 1.5, (rep["held_out_psnr"], ref["held_out_psnr"])


@pytest.mark.slow
def test_a_late_view_with_a_wrong_pose_gets_it_refined(tmp_path):
    """The last view lands after pose refinement started, turned 1.5° off (about 2 px of this
    tiny camera): it is aligned to the field before its rays train it, and ends nearer its true
    pose than it came, as the field's box sees it (how far the box's points move in its camera)."""
    from fitngp.fitting.field.synthetic import BOX_MAX, BOX_MIN, hemisphere_poses

    torch.set_num_threads(1)
    ds = load_dataset(write_scene(tmp_path / "ds", n_views=14, width=64, height=48))
    true = hemisphere_poses(14)
    late = 2                      # view 2 is turned off and lands last (the trainer's slot 13)
    T = ds.frames[late].base_T_cam.copy()
    c, s = np.cos(np.radians(1.5)), np.sin(np.radians(1.5))
    T[:3, :3] = T[:3, :3] @ np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])
    ds.frames[late] = replace(ds.frames[late], base_T_cam=T)
    # density_init -4: from the default transparent start, the tiny field is too faint at step 32 for
    # the late view's alignment to halve its error in this 160-step budget (8.0 -> 5.5 mm)
    cfg = tiny_config(max_steps=160, stream_min_views=6, stream_poll_steps=5, stream_lead=0.75,
                      per_frame_lr_scale=1.0, pose_start=0.2, pose_accumulate=8, stream_align_iterations=40,
                      holdout_every=0, density_init=-4.0)
    order = [4, 0, 9, 13, 7, 1, 12, 3, 10, 5, 8, 11, 6, late]
    intake, _ = _intake(ds, 6, order)
    field, rep = train_field(ds, cfg, tmp_path / "out", intake=intake)
    slot = len(ds) - 1
    aligned = [e for e in rep["pose_refinement"]["events"] if e["event"] == "stream_align" and slot in e["frames"]]
    assert aligned and aligned[0]["step"] >= 0.2 * 160 and aligned[0]["kept"], rep["pose_refinement"]["events"]
    g = np.stack(np.meshgrid(*[np.linspace(a, b, 4) for a, b in zip(BOX_MIN, BOX_MAX)]), -1).reshape(-1, 3)

    def workspace_mm(P):
        def cam(M):
            Mi = np.linalg.inv(M)
            return g @ Mi[:3, :3].T + Mi[:3, 3]
        return float(np.median(np.linalg.norm(cam(P) - cam(true[late]), axis=1)) * 1000)

    before, after = workspace_mm(T), workspace_mm(field.refined_poses[late])
    assert after < 0.5 * before, (before, after)


def test_scan_feed_reads_the_folder_again_only_when_a_view_landed():
    reads = []

    def load():
        reads.append(1)
        return Dataset(None, [], {})  # type: ignore[arg-type]

    feed = ScanFeed(load, expected=3)
    intake = feed.intake()
    intake.poll()
    intake.poll()
    assert len(reads) == 1 and not intake.finished()
    feed.landed()
    intake.poll()
    assert len(reads) == 2
    feed.close()
    assert intake.finished()
    intake.poll()
    assert len(reads) == 3


def test_step_cap_paces_by_views():
    assert step_cap(800, 0.75, 0, 78) == 0
    assert step_cap(800, 0.75, 39, 78) == 300
    assert step_cap(800, 0.75, 78, 78) == 600
    assert step_cap(800, 1.0, 90, 78) == 800


def test_cells_a_late_view_first_sees_are_not_pruned_before_their_warm_up():
    """A transparent field prunes every cell still at its initial density once the warm-up is
    over. While a scan streams in, the cells the newest view is the first to see must stay
    occupied for a warm-up of their own, or a part only the later views see is pruned before
    its first ray lands and never grows back; cells no view has seen may go (no ray reaches them)."""
    from fitngp.camera import Intrinsics
    from fitngp.fitting.field.model import FieldModel
    from fitngp.fitting.field.stream import SeenCells

    lo, hi = torch.tensor([0.0, 0.0, 0.0]), torch.tensor([0.2, 0.2, 0.04])
    model = FieldModel(lo, hi, 0.004)
    K = Intrinsics(fx=200.0, fy=200.0, cx=32.0, cy=24.0, width=64, height=48)

    def looking_down_at(x, y):
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])   # OpenCV axes, z down onto the table
        T[:3, 3] = [x, y, 0.3]
        return T

    seen = SeenCells(lo, hi)
    seen.mark(K, looking_down_at(0.05, 0.05), step=0)     # the first views: one corner of the box
    xs, ys, _ = model.cell_centres_axes()
    near = (torch.abs(xs - 0.05) < 0.01)[:, None] & (torch.abs(ys - 0.05) < 0.01)[None, :]
    far = (torch.abs(xs - 0.15) < 0.01)[:, None] & (torch.abs(ys - 0.15) < 0.01)[None, :]
    # during the warm-up nothing is pruned anyway; after it, neither corner is kept: the first is
    # trained and the second is seen by no view yet
    assert seen.keep(model, 100, grace=80) is None
    model.update_occupancy(0.01, keep=seen.keep(model, 100, grace=80))
    assert not model.occupancy[far].any() and not model.occupancy[near].any()
    # a view of the far corner lands at step 100: its cells are occupied again until step 180
    seen.mark(K, looking_down_at(0.15, 0.15), step=100)
    for step, kept in ((120, True), (179, True), (180, False)):
        model.update_occupancy(0.01, keep=seen.keep(model, step, grace=80))
        assert bool(model.occupancy[far].all()) is kept, step
        assert not model.occupancy[near].any()


def test_a_streamed_cell_gets_the_pruning_schedule_the_whole_box_gets_after_the_scan():
    """Each cell, counted from the step a view first saw it: kept whatever its density for
    ``early_prune_step`` steps, then pruned at the lenient threshold until ``warmup_steps``, then at
    the full one. The first views' cells are no longer kept through the whole warm-up (a stream's
    first 80 steps were full-box steps)."""
    from types import SimpleNamespace

    from fitngp.camera import Intrinsics
    from fitngp.fitting.config import FieldConfig
    from fitngp.fitting.field.model import FieldModel
    from fitngp.fitting.field.stream import SeenCells
    from fitngp.fitting.field.train import _Trainer

    lo, hi = torch.tensor([0.0, 0.0, 0.0]), torch.tensor([0.2, 0.2, 0.04])
    model = FieldModel(lo, hi, 0.004)
    K = Intrinsics(fx=200.0, fy=200.0, cx=32.0, cy=24.0, width=64, height=48)
    cfg = FieldConfig()
    assert (cfg.early_prune_step, cfg.warmup_steps, cfg.early_prune_ratio) == (20, 80, 0.5)
    # a density between the lenient threshold and the full one everywhere
    opacity = 0.75 * cfg.occupancy_threshold
    sigma = -np.log(1 - opacity) / float(model.step)
    model.vertex_sigma = lambda: torch.full(tuple(n + 1 for n in model.occupancy.shape), float(sigma))
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.1, 0.1, 0.3]
    seen = SeenCells(lo, hi)
    tr = SimpleNamespace(cfg=cfg, step=0, pruned=False, seen=seen, model=model, scan_open=False)
    xs, ys, _ = model.cell_centres_axes()

    def around(x, y):
        return (torch.abs(xs - x) < 0.01)[:, None] & (torch.abs(ys - y) < 0.01)[None, :]

    first, late = around(0.1, 0.1), around(0.17, 0.17)   # seen by the first view / by a late one only

    def occupied_at(step, density=sigma):
        model.vertex_sigma = lambda: torch.full(tuple(n + 1 for n in model.occupancy.shape), float(density))
        tr.step = step
        _Trainer.update_occupancy(tr)
        return bool(model.occupancy[first].all()), bool(model.occupancy[late].all())

    seen.mark(K, T, step=0)
    assert occupied_at(20) == (True, True)      # the lenient first pruning: the whole box alike
    assert occupied_at(20, 0.0) == (False, False)   # nothing kept at it (it was kept to step 80)
    tr.scan_open = True
    assert occupied_at(100) == (True, True)     # past the warm-up, views still to land: still lenient
    tr.scan_open = False
    assert occupied_at(100) == (False, False)   # past the warm-up, the scan in: the full threshold
    # a late view first sees the far corner at step 200: kept to 220, lenient to 280, then full
    T2 = T.copy()
    T2[:3, 3] = [0.17, 0.17, 0.3]
    seen.mark(K, T2, step=200)
    assert occupied_at(219, 0.0) == (False, True) and occupied_at(220, 0.0) == (False, False)
    assert occupied_at(279) == (False, True) and occupied_at(280) == (False, False)


def test_the_lenient_pruning_keeps_the_cells_next_to_the_table():
    """A washer or a small nut is 2 mm tall: the table's texture paints it before the density forms,
    and the lenient pruning at ``early_prune_step`` removed its cells for good (on the realistic suite's
    r1 both washers and the M3 nut had no density at all). The cells within ``early_prune_floor_m`` of
    the table stay occupied until the warm-up's end; then the full threshold decides."""
    from types import SimpleNamespace

    from fitngp.fitting.config import FieldConfig
    from fitngp.fitting.field.model import FieldModel
    from fitngp.fitting.field.train import _Trainer

    lo, hi = torch.tensor([0.0, 0.0, 0.0]), torch.tensor([0.2, 0.2, 0.04])
    model = FieldModel(lo, hi, 0.004)
    model.vertex_sigma = lambda: torch.zeros(tuple(n + 1 for n in model.occupancy.shape))   # transparent
    cfg = FieldConfig()
    assert cfg.early_prune_floor_m == 0.004
    tr = SimpleNamespace(cfg=cfg, step=20, pruned=False, seen=None, model=model, scan_open=False)
    _Trainer.update_occupancy(tr)
    _, _, zs = model.cell_centres_axes()
    assert bool(model.occupancy[:, :, zs < 0.004].all()) and not model.occupancy[:, :, zs > 0.004].any()
    tr.step = 80   # the warm-up is over: nothing formed there, nothing kept
    _Trainer.update_occupancy(tr)
    assert not model.occupancy.any()
    tr.step, tr.cfg = 20, FieldConfig(early_prune_floor_m=0.0)   # off: the floor goes with the rest
    _Trainer.update_occupancy(tr)
    assert not model.occupancy.any()
