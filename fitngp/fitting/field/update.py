"""Update a trained field where new views were added (the rescan), without retraining it all.

The new frames' camera poses are first refined against the field as it is (the field held still,
each new frame's correction fitted to its own rays, :func:`~fitngp.fitting.field.train.fit_frame_poses`,
kept only where it lowers the photometric error), then each affected box gets its local field
trained again on every frame's rays that end in it, old and new (warm-started from the local field
it replaces, or from the global field for a box that had none). Boxes nothing changed keep their
local fields; the global field is left as it was.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from fitngp.dataset import Dataset
from fitngp.fitting.field.field import Field
from fitngp.fitting.field.poses import PoseCorrections

DEG = np.pi / 180.0


def _box_of(field: Field, centre: np.ndarray) -> int:
    """Index of the local field whose box holds ``centre`` (-1: none)."""
    for k, lm in enumerate(field.local_models):
        lo, hi = lm.box_min.cpu().numpy(), lm.box_max.cpu().numpy()
        if np.all(centre >= lo) and np.all(centre <= hi):
            return k
    return -1


def refine_new_poses(field: Field, dataset: Dataset, poses: np.ndarray, new: list[int], cfg,
                     iterations: int = 40) -> dict[str, Any]:
    """Fit the pose corrections of the frames ``new`` (indices into ``dataset``) to the field held
    still; ``poses`` (N, 4, 4) is updated in place where that lowered the photometric error."""
    from fitngp.fitting.field.data import box_rays
    from fitngp.fitting.field.train import fit_frame_poses, frame_weights

    if not new or not cfg.refine_poses:
        return {"frames": len(new), "kept": False, "skipped": "pose refinement is off" if new else "no new frames"}
    dev = field.device
    lo, hi = field.box
    rays = box_rays(dataset, new, poses, lo, hi, max(cfg.downscale, 2), dev)
    corr = PoseCorrections(poses, device=dev)
    w = frame_weights(rays.frame, rays.texture, len(poses))
    g = torch.Generator(device=dev).manual_seed(cfg.seed + 17)
    before, after = fit_frame_poses(field.model, corr, rays.frame, rays.dirs_cam, rays.rgb.float() / 255.0,
                                    w, iterations, 256 * len(new), cfg.pose_align_lr_translation,
                                    cfg.pose_align_lr_rotation, g, shared=False,
                                    limits=(cfg.max_pose_translation, cfg.max_pose_rotation_deg * DEG))
    kept = after < before
    if kept:
        refined = corr.refined()
        poses[new] = refined[new]
    return {"frames": len(new), "loss_before": before, "loss_after": after, "kept": bool(kept)}


def update_local_fields(field: Field, dataset: Dataset, boxes: list[tuple[np.ndarray, np.ndarray]],
                        centres: list[np.ndarray], cfg, out_dir: str | Path, new_frames: list[int],
                        should_stop=None, progress=None) -> dict[str, Any]:
    """Retrain the local fields at ``centres`` (each one's box, or ``boxes[i]`` where none holds it)
    on all of ``dataset``'s frames, after refining the poses of ``new_frames``; saves the field to
    ``out_dir`` (its checkpoint and ``refined_poses`` grow by the new frames). Returns a report."""
    from fitngp.fitting.field.train import train_local_field

    if cfg.threads > 0:  # as train_field: two threads on two busy cores were ~10× slower (docs/field.md)
        torch.set_num_threads(cfg.threads)
    n = len(dataset)
    poses = dataset.poses()
    if field.refined_poses is not None:
        # the field's refined poses are those of the frames it had: every frame but the new ones
        # (a first update), or every frame (an update resumed after its poses were saved)
        old = np.asarray(field.refined_poses, float)
        new = set(new_frames)
        keep = [i for i in range(n) if i not in new]
        if len(old) == len(keep):
            poses[keep] = old
        elif len(old) == n:
            poses[:] = old
    report: dict[str, Any] = {"poses": refine_new_poses(field, dataset, poses, new_frames, cfg), "boxes": []}
    done: set[int] = set()
    for c, (lo, hi) in zip(centres, boxes):
        if should_stop is not None and should_stop():
            report["stopped"] = True
            break
        k = _box_of(field, np.asarray(c, float))
        if k in done:
            continue
        if k >= 0:
            lm_old = field.local_models[k]
            lo, hi = lm_old.box_min.cpu().numpy(), lm_old.box_max.cpu().numpy()
            init = lm_old
        else:
            init = field.model
        lm, rep = train_local_field(dataset, lo, hi, cfg, poses=poses, init_from=init, budget_s=cfg.budget_s,
                                    max_steps=cfg.local_steps, progress=progress, phase="rescan local")
        if k >= 0:
            field.local_models[k] = lm
            done.add(k)
        else:
            field.local_models.append(lm)
            done.add(len(field.local_models) - 1)
        report["boxes"].append({**rep, "replaced": k})
    field.refined_poses = poses
    field.meta = {**field.meta, "rescanned_frames": int(len(new_frames))}
    field.save(out_dir)
    return report
