"""`field train --resume` keeps what was done and ends where an uninterrupted run ends: the local
fields that finished before an interruption (or a finished field's, all of them) come back from
the checkpoint, not retrained and not lost (issue #25: a finished field resumed lost its local
fields 5 → 0); a stopped or killed global field resumes to the grids and poses of one never
interrupted."""

from __future__ import annotations

import pytest
import torch
from test_field_train import tiny_config

from fitngp.dataset import load_dataset
from fitngp.fitting.field import load_field, train_field
from fitngp.fitting.field.synthetic import write_scene


def local_config():
    # 40 steps: too few for parts to grow solid from the default transparent start, so this field
    # starts in the fog (raw -4) that its objects' cells keep: local fields need solid clusters
    return tiny_config(max_steps=40, voxel_schedule=(0.004,), schedule_at=(0.0,), local_fields=True,
                       local_steps=4, local_voxel=0.002, max_local_fields=3, refine_poses=False, density_init=-4.0)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    torch.set_num_threads(1)
    ds = load_dataset(write_scene(tmp_path_factory.mktemp("scene") / "ds", n_views=10, width=48, height=36))
    out = tmp_path_factory.mktemp("field")
    field, report = train_field(ds, local_config(), out)
    return ds, out, field, report


def _states(field):
    return [{k: v.clone() for k, v in m.grid_state()["state"].items()} for m in field.local_models]


def test_a_finished_field_resumed_keeps_its_local_fields(finished):
    ds, out, field, report = finished
    n = len(field.local_models)
    assert n >= 1 and len(report["local_fields"]) == n
    before = _states(load_field(out, device="cpu"))
    again, rep = train_field(ds, local_config(), out, resume=True)
    assert len(again.local_models) == n and len(rep["local_fields"]) == n
    after = _states(load_field(out, device="cpu"))
    for a, b in zip(before, after):  # restored as they were, not trained again
        assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_local_field_cut_short_is_trained_again_on_resume(finished, tmp_path):
    ds, _out, field, _report = finished
    n = len(field.local_models)
    cfg = local_config()
    polls = [0]

    def stop_inside_the_first_local():
        # polled once per global step (40), before each local field, then once per local step
        polls[0] += 1
        return polls[0] > cfg.max_steps + 2

    _f, rep = train_field(ds, cfg, tmp_path, should_stop=stop_inside_the_first_local)
    assert rep["stopped_by"] == "stopped" and rep["local_fields"][0]["stopped_by"] == "stopped"
    resumed, rep2 = train_field(ds, cfg, tmp_path, resume=True)
    assert len(resumed.local_models) == n and rep2["stopped_by"] == "max_steps"
    assert [r["stopped_by"] for r in rep2["local_fields"]] == ["max_steps"] * n  # not kept half-trained
    assert rep2["local_fields"][0]["steps"] == cfg.local_steps


@pytest.mark.slow
@pytest.mark.parametrize("how", ["stop", "kill"])
def test_an_interrupted_field_resumes_to_the_uninterrupted_one(finished, tmp_path, how):
    """A stop (checkpoint at the stop) or a kill -9 (the last periodic checkpoint) then --resume:
    the same grids and poses as a run never interrupted (random streams, optimiser moments and the
    loop's state are in the checkpoint)."""
    ds = finished[0]
    cfg = tiny_config(max_steps=30, voxel_schedule=(0.004,), schedule_at=(0.0,), eval_every_steps=10,
                      checkpoint_every_steps=20, warmup_steps=8, refine_poses=True, pose_start=0.2)
    clean, _ = train_field(ds, cfg, tmp_path / "clean")
    polls = [0]

    def stop_at_13():
        polls[0] += 1
        return polls[0] > 13

    if how == "stop":
        _f, rep = train_field(ds, cfg, tmp_path / "cut", should_stop=stop_at_13)
        assert rep["stopped_by"] == "stopped" and rep["steps"] == 13
    else:  # the process dies between checkpoints: the one of step 20 is what is on disk
        class Killed(Exception):
            """The process killed between two checkpoints."""

        def die_before_the_checkpoint_of_step_30(p):
            if p.step >= 30:
                raise Killed

        with pytest.raises(Killed):
            train_field(ds, cfg, tmp_path / "cut", progress=die_before_the_checkpoint_of_step_30)
    resumed, rep2 = train_field(ds, cfg, tmp_path / "cut", resume=True)
    assert rep2["steps"] == 30
    a, b = clean.model.grid_state()["state"], resumed.model.grid_state()["state"]
    for k in a:
        assert torch.allclose(a[k].float(), b[k].float(), atol=1e-6), k
    assert abs(clean.refined_poses - resumed.refined_poses).max() < 1e-7
