"""`field train --resume` keeps what was done and ends where an uninterrupted run ends: the local
fields that finished before an interruption (or a finished field's, all of them) come back from
the checkpoint, not retrained and not lost (issue #25: a finished field resumed lost its local
fields 5 → 0); a stopped or killed global field resumes to the grids and poses of one never
interrupted."""

from __future__ import annotations

import os
from dataclasses import replace

import pytest
import torch
from test_field_train import tiny_config

from fitngp.dataset import load_dataset
from fitngp.fitting.field import load_field, train_field
from fitngp.fitting.field.synthetic import write_scene
from fitngp.fitting.field.train import local_workers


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



def test_local_fields_trained_at_once_are_the_fields_trained_one_after_another(finished, tmp_path):
    """``field.local_workers``: each local field on its own thread gives the same grids as one after
    another, joined in box order, and the bar never steps back while they train together."""
    ds = finished[0]
    cfg = replace(local_config(), max_steps=80)   # 80 steps: this scene's two parts, two local fields
    one, rep1 = train_field(ds, replace(cfg, local_workers=1), tmp_path / "one")
    assert len(one.local_models) == 2
    seen = []
    two, rep2 = train_field(ds, replace(cfg, local_workers=2), tmp_path / "two",
                            progress=lambda p: seen.append((p.phase, p.step)))
    assert [r["box_min"] for r in rep2["local_fields"]] == [r["box_min"] for r in rep1["local_fields"]]
    for a, b in zip(_states(one), _states(two)):
        assert all(torch.equal(a[k], b[k]) for k in a)
    local = [(int(ph.split()[1].split("/")[0]), st) for ph, st in seen if ph.startswith("local ")]
    assert local and local == sorted(local), "the local fields' progress went back"
    assert local[-1] == (2, cfg.local_steps)


def test_the_auto_local_workers_share_the_cores(monkeypatch):
    cfg = local_config()
    monkeypatch.setattr(os, "sched_getaffinity", lambda _pid: {0, 1}, raising=False)
    cpu = torch.device("cpu")
    assert local_workers(replace(cfg, threads=1), cpu, 5) == 2
    assert local_workers(replace(cfg, threads=2), cpu, 5) == 1
    assert local_workers(replace(cfg, threads=0), cpu, 5) == 1      # each field takes all cores already
    assert local_workers(replace(cfg, threads=1), cpu, 1) == 1      # never more than the fields
    assert local_workers(replace(cfg, threads=1), torch.device("meta"), 5) == 1   # not a CPU: one
    assert local_workers(replace(cfg, threads=1, local_workers=3), cpu, 5) == 3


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


def test_a_step_split_over_threads_is_deterministic_and_resumes_to_the_uninterrupted_field(finished, tmp_path):
    """``field.step_threads`` 2: each step's batch in two parts on two threads, their gradients
    added in a fixed order: the same seed gives the same grids and poses, a stop and --resume ends
    where an uninterrupted run ends (the parts' random streams are in the checkpoint), and the
    field learns as the single pass does."""
    ds = finished[0]
    cfg = tiny_config(max_steps=30, voxel_schedule=(0.004,), schedule_at=(0.0,), eval_every_steps=10,
                      checkpoint_every_steps=20, warmup_steps=8, refine_poses=True, pose_start=0.2, step_threads=2)
    clean, rep = train_field(ds, cfg, tmp_path / "clean")
    again, _ = train_field(ds, cfg, tmp_path / "again")
    polls = [0]

    def stop_at_13():
        polls[0] += 1
        return polls[0] > 13

    _f, cut = train_field(ds, cfg, tmp_path / "cut", should_stop=stop_at_13)
    assert cut["stopped_by"] == "stopped" and cut["steps"] == 13
    resumed, _ = train_field(ds, cfg, tmp_path / "cut", resume=True)
    a = clean.model.grid_state()["state"]
    for other in (again, resumed):
        b = other.model.grid_state()["state"]
        assert all(torch.equal(a[k], b[k]) for k in a)
        assert abs(clean.refined_poses - other.refined_poses).max() < 1e-7
    single, rep1 = train_field(ds, replace(cfg, step_threads=1), tmp_path / "single")
    assert not torch.equal(single.model.grid_state()["state"]["density.data"], a["density.data"])  # its own streams
    assert abs(rep["held_out_psnr"] - rep1["held_out_psnr"]) < 1.0
