"""Training: the global field with camera pose refinement, then fine local fields.

Public entry points: :func:`train_field` (the pipeline's), :func:`train_local_field`.
"""

from __future__ import annotations

import copy
import math
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from fitngp.camera import cam_to_gl
from fitngp.dataset import Dataset, DatasetError
from fitngp.fitting.config import FieldConfig
from fitngp.fitting.field.data import (
    RayTable,
    box_rays,
    camera_dirs,
    downscale_image,
    intrinsics_at,
    scan_centre,
    texture_magnitude,
)
from fitngp.fitting.field.field import Field, model_from_spec, read_checkpoint, resolve_device
from fitngp.fitting.field.grid import Texture2D
from fitngp.fitting.field.model import FieldModel, RayBundle
from fitngp.fitting.field.poses import DEG, PoseCorrections, predict_corrections
from fitngp.fitting.field.stream import (
    SeenCells,
    ViewIntake,
    align_new_frames,
    concat_rays,
    padded_poses,
    reorder_frames,
    step_cap,
)
from fitngp.geometry import apply_motion, common_motion, pose_error
from fitngp.io import atomic_write_json


@dataclass(frozen=True)
class FieldProgress:
    """One progress event of field training (sent every few steps and at each evaluation)."""

    phase: str
    """``global`` or ``local i/n``."""
    step: int
    total: int
    """The step budget of this phase (training may end earlier on its time budget)."""
    loss: float
    psnr: float | None
    """Last held-out PSNR, dB (None before the first evaluation)."""
    elapsed: float
    """Seconds since training started (all phases)."""
    samples_per_ray: float = 0.0
    occupied: float = 1.0


ProgressFn = Callable[[FieldProgress], None]


def _make_optimiser(model: FieldModel, cfg: FieldConfig, lr_scale: float = 1.0) -> torch.optim.Optimizer:
    groups = [
        {"params": [model.density.data], "lr": cfg.lr_density * lr_scale},
        {"params": [model.colour.data, *model.table.parameters()], "lr": cfg.lr_colour * lr_scale},
        {"params": list(model.mlp.parameters()), "lr": cfg.lr_mlp * lr_scale},
    ]
    return _adam(groups, betas=(0.9, 0.99), eps=1e-15)


def _adam(groups, **kw) -> torch.optim.Optimizer:
    # fused Adam is 3–4× faster than foreach on this CPU (PROBES.md); older builds lack it
    try:
        return torch.optim.Adam(groups, fused=True, **kw)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(groups, **kw)


def _psnr(mse: float) -> float:
    return float(-10.0 * math.log10(max(mse, 1e-10)))


def _tv_loss(model: FieldModel, n: int, generator: torch.Generator) -> torch.Tensor:
    """Total variation of the raw density at ``n`` random vertices (a full-grid TV per step
    would cost more than the rendering)."""
    X, Y, Z = model.density.shape
    dev = model.device
    i = torch.randint(0, X - 1, (n,), device=dev, generator=generator)
    j = torch.randint(0, Y - 1, (n,), device=dev, generator=generator)
    k = torch.randint(0, Z - 1, (n,), device=dev, generator=generator)
    base = (i * Y + j) * Z + k
    data = model.density.data[:, 0]
    v = data[base]
    return ((data[base + Y * Z] - v) ** 2 + (data[base + Z] - v) ** 2 + (data[base + 1] - v) ** 2).mean()


def floor_cells(model: FieldModel, height: float) -> torch.Tensor | None:
    """The occupancy cells within ``height`` of the table (the box's floor; at least the lowest
    layer), as a bool mask over the occupancy grid; None for a height of 0. They stay occupied
    through the lenient pruning (``FieldConfig.early_prune_floor_m``)."""
    if height <= 0:
        return None
    xs, ys, zs = model.cell_centres_axes()
    low = (zs - model.box_min[2]) < height
    low[0] = True
    return low[None, None, :].expand(len(xs), len(ys), len(zs))


class _Trainer:
    """One field (global or local) trained on a ray table, with optional pose refinement."""

    def __init__(self, model: FieldModel, rays: RayTable, poses: PoseCorrections, cfg: FieldConfig,
                 voxels: tuple[float, ...], schedule_at: tuple[float, ...], refine: bool, seed: int,
                 generator_device: torch.device, learn_appearance: bool = True, step_threads: int = 1):
        self.model = model
        self.rays = rays
        self.poses = poses
        self.cfg = cfg
        self.voxels = voxels
        self.schedule_at = schedule_at
        self.refine = refine
        self.gen = torch.Generator(device=generator_device)
        self.gen.manual_seed(seed)
        # field.step_threads: the other parts of each step's batch, each with its own random stream
        self._part_gens = [torch.Generator(device=generator_device) for _ in range(max(step_threads, 1) - 1)]
        for j, g in enumerate(self._part_gens):
            g.manual_seed(seed + 7919 * (j + 1))
        threads = torch.get_num_threads()
        self._pool = (ThreadPoolExecutor(max_workers=len(self._part_gens), thread_name_prefix="field-step",
                                         initializer=torch.set_num_threads, initargs=(threads,))
                      if self._part_gens else None)
        self.opt = _make_optimiser(model, cfg)
        self.pose_lr_scale = 1.0
        self.pose_opt = self._pose_opt()
        self._pose_grads = 0  # steps whose pose gradients wait for the next pose update
        self.app_opt = (_adam([{"params": [poses.gain, poses.bias], "lr": cfg.lr_appearance}])
                        if cfg.appearance and learn_appearance else None)
        self.step = 0
        self.level = 0
        self.losses: list[float] = []
        self.samples_per_ray = 0.0
        self.occupied = 1.0
        self.pruned = False  # True once the occupancy reflects a trained density (warm start)
        self.seen: SeenCells | None = None  # streaming: where the landed views have looked
        self.scan_open = False  # streaming: views are still to land (no pruning at the full threshold yet)

    def update_occupancy(self) -> float:
        """The model's occupancy from its density. While a scan streams in, a cell a view first
        saw fewer than ``early_prune_step`` steps ago stays occupied whatever its density, and one
        it first saw fewer than ``warmup_steps`` ago is pruned at the lenient threshold: each cell
        gets the schedule the whole box gets after the scan (stream.SeenCells). Keeping the first
        views' cells for the whole warm-up made a stream's first 80 steps full-box steps (~4× a
        pruned one's cost): the scan's whole minute on 2 cores. And no cell is pruned at the full
        threshold before the last view has landed (``scan_open``): a part that the first views saw
        only badly (one of the default scene's M8 nuts, by step 80 of a stream with 44 of 78 views in)
        has not formed by the warm-up's end, as it has after the scan."""
        c = self.cfg
        lenient_thr = c.occupancy_threshold * c.early_prune_ratio   # the lenient early pruning (early_prune_step)
        lenient = (self.step < c.warmup_steps or self.scan_open) and not self.pruned
        thr: float | torch.Tensor = lenient_thr if lenient else c.occupancy_threshold
        keep = floor_cells(self.model, c.early_prune_floor_m) if lenient else None
        if self.seen is not None:
            e = c.early_prune_step
            hold = e if 0 < e < c.warmup_steps else c.warmup_steps   # kept whatever the density
            seen = self.seen.keep(self.model, self.step, hold)
            if seen is not None:
                keep = seen if keep is None else keep | seen
            young = None if lenient or hold == c.warmup_steps else self.seen.keep(self.model, self.step,
                                                                                  c.warmup_steps)
            if young is not None:
                thr = torch.where(young, lenient_thr, c.occupancy_threshold)
        return self.model.update_occupancy(thr, keep=keep)

    def prunes_now(self) -> bool:
        """Whether the occupancy is recomputed after this step: every ``occupancy_every`` steps
        from the warm-up's end, and, leniently, from ``early_prune_step`` on."""
        c = self.cfg
        if self.step >= c.warmup_steps:
            return self.step % c.occupancy_every == 0
        e = c.early_prune_step
        return 0 < e <= self.step and (self.step == e or self.step % c.occupancy_every == 0)

    def mark_seen(self, dataset: Dataset, frames: list[int], nominal: np.ndarray) -> None:
        """Streaming: record where these training views look (stream.SeenCells)."""
        if self.seen is not None:
            for i in frames:
                self.seen.mark(dataset.frames[i].intrinsics, nominal[i], self.step)

    def _pose_opt(self) -> torch.optim.Optimizer:
        c = self.cfg
        k = self.pose_lr_scale
        f = c.per_frame_lr_scale
        return _adam([{"params": [self.poses.rho_shared], "lr": c.lr_pose_translation * k},
                      {"params": [self.poses.phi_shared], "lr": c.lr_pose_rotation * k},
                      {"params": [self.poses.rho], "lr": max(c.lr_pose_translation * k * f, 1e-12)},
                      {"params": [self.poses.phi], "lr": max(c.lr_pose_rotation * k * f, 1e-12)}])

    def set_level(self, frac: float) -> bool:
        """Coarse-to-fine: move to the voxel size scheduled at ``frac`` of the budget."""
        lvl = 0
        for i, at in enumerate(self.schedule_at):
            if frac >= at:
                lvl = i
        lvl = min(lvl, len(self.voxels) - 1)
        if lvl <= self.level and self.step > 0:
            return False
        if lvl != self.level or abs(self.model.voxel - self.voxels[lvl]) > 1e-12:
            self.level = lvl
            self.model.set_voxel(self.voxels[lvl])
            self.opt = _make_optimiser(self.model, self.cfg)
            if self.step >= self.cfg.warmup_steps or self.pruned:
                # the resampled density is the same function: prune it at once (resetting to
                # all-occupied cost a local field ~15× in samples until its next update)
                self.occupied = self.update_occupancy()
            return True
        return False

    def pose_only(self, frac: float) -> bool:
        a, b = self.cfg.pose_only_window
        return self.refine and a <= frac < b and self.step >= self.cfg.warmup_steps

    def _loss(self, idx: torch.Tensor, gen: torch.Generator, pose_on: bool
              ) -> tuple[torch.Tensor, torch.Tensor, int]:
        """(loss, photometric mse, samples) of the rays ``idx``, means over them; the total
        variation, which does not depend on the rays, is the caller's."""
        c = self.cfg
        fr = self.rays.frame[idx]
        if pose_on:
            R, t = self.poses.rotation_translation()
        else:
            with torch.no_grad():
                R, t = self.poses.rotation_translation()
        d = (R[fr] @ self.rays.dirs_cam[idx][:, :, None])[:, :, 0]
        o = t[fr]
        out = self.model.render(RayBundle(o, d), jitter=True, generator=gen, need_losses=True)
        target = self.rays.rgb[idx].float() / 255.0
        rgb = self.poses.appearance(out["rgb"], fr) if c.appearance else out["rgb"]
        mse = ((rgb - target) ** 2).mean()
        loss = mse
        if self.app_opt is not None:
            # a prior at zero: the colour grid and a common gain of all images are one ambiguity
            loss = loss + c.lambda_appearance * (self.poses.gain[fr] ** 2 + self.poses.bias[fr] ** 2).mean()
        if c.lambda_distortion > 0:
            loss = loss + c.lambda_distortion * out["distortion"].mean()
        if c.lambda_sparsity > 0:
            loss = loss + c.lambda_sparsity * out["opacity"].mean()
        if c.lambda_entropy > 0:
            loss = loss + c.lambda_entropy * out["entropy"].mean()
        if pose_on and c.lambda_pose_prior > 0:
            # a Gaussian prior at a third of the clamp: keeps the weakly observed directions
            # (rotation about the scan centre traded for translation) near the nominal poses
            # on the per-frame part only: with a free correction per frame, a common shift
            # of all cameras in the base frame (x, y, yaw: the table plane pins the rest)
            # costs nothing photometrically, and without a prior the whole scan drifts
            st = c.max_pose_translation / 3
            sr = c.max_pose_rotation_deg * DEG / 3
            prior = ((self.poses.rho / st) ** 2).sum(1) + ((self.poses.phi / sr) ** 2).sum(1)
            loss = loss + c.lambda_pose_prior * prior[fr].mean()
        return loss, mse, int(out["n_samples"])

    def _params(self, pose_on: bool) -> list[torch.Tensor]:
        ps = [q for g in self.opt.param_groups for q in g["params"]]
        if pose_on:
            ps += [q for g in self.pose_opt.param_groups for q in g["params"]]
        if self.app_opt is not None:
            ps += [q for g in self.app_opt.param_groups for q in g["params"]]
        return ps

    def _part_grads(self, idx: torch.Tensor, gen: torch.Generator, pose_on: bool, params: list[torch.Tensor],
                    weight: float) -> tuple[list[torch.Tensor | None], torch.Tensor, int]:
        """The gradients of ``weight`` × the loss of the rays ``idx`` (a part of the step's batch;
        on a worker thread, where grad mode is its own), without touching ``.grad``."""
        with torch.enable_grad():
            loss, mse, n = self._loss(idx, gen, pose_on)
            grads = torch.autograd.grad(weight * loss, params, allow_unused=True)
        return list(grads), mse.detach(), n

    def train_step(self, frac: float) -> float:
        c = self.cfg
        m = self.model
        B = min(c.batch_rays, len(self.rays))
        idx = torch.randint(0, len(self.rays), (B,), device=m.device, generator=self.gen)
        frozen = self.pose_only(frac)
        pose_on = frozen or (self.refine and c.pose_start <= frac < c.pose_stop and self.step >= c.warmup_steps)
        k = len(self._part_gens) + 1
        self.opt.zero_grad(set_to_none=True)
        if not pose_on:   # with it on, its gradients add up over pose_accumulate steps (below)
            self.pose_opt.zero_grad(set_to_none=True)
        if self.app_opt is not None:
            self.app_opt.zero_grad(set_to_none=True)
        with torch.set_grad_enabled(True):
            if k == 1 or B < 2 * k:
                loss, mse_t, n = self._loss(idx, self.gen, pose_on)
                if c.lambda_tv > 0:
                    loss = loss + c.lambda_tv * _tv_loss(m, 16384, self.gen)
                loss.backward()
                mse = float(mse_t.detach())
            else:
                # the batch in k parts at once, one per thread (field.step_threads): each part's
                # gradients of its share of the mean loss, added in a fixed order (the same field
                # from the same seed), the part generators' own random streams
                parts = idx.tensor_split(k)
                params = self._params(pose_on)
                assert self._pool is not None
                futures = [self._pool.submit(self._part_grads, parts[j + 1], g, pose_on, params,
                                             len(parts[j + 1]) / B) for j, g in enumerate(self._part_gens)]
                first = self._part_grads(parts[0], self.gen, pose_on, params, len(parts[0]) / B)
                if c.lambda_tv > 0:
                    tv = torch.autograd.grad(c.lambda_tv * _tv_loss(m, 16384, self.gen), params, allow_unused=True)
                    first[0][:] = [b if a is None else (a if b is None else a + b) for a, b in zip(first[0], tv)]
                results = [first] + [f.result() for f in futures]
                for i, q in enumerate(params):
                    g: torch.Tensor | None = None
                    for grads, _, _ in results:
                        gi = grads[i]
                        if gi is not None:
                            g = gi if g is None else g + gi
                    if g is not None:   # the pose gradients add up over steps, as backward() adds them
                        q.grad = g if q.grad is None else q.grad + g
                mse = sum(float(r[1]) * len(pt) for r, pt in zip(results, parts)) / B
                n = sum(r[2] for r in results)
            if not frozen:  # in the pose-only window the field holds still and cannot absorb the error
                self.opt.step()
                if self.app_opt is not None:
                    self.app_opt.step()
            # the pose gradients add up over pose_accumulate steps before one pose update: a step's
            # batch holds only ~batch_rays / frames rays of each frame, and Adam, which normalises
            # each parameter's step, turns such noisy per-frame gradients into a random walk
            self._pose_grads += 1 if pose_on else 0
            if pose_on and self._pose_grads >= c.pose_accumulate:
                self.pose_opt.step()
                self.pose_opt.zero_grad(set_to_none=True)
                self._pose_grads = 0
                self.poses.clamp_(c.max_pose_translation, c.max_pose_rotation_deg * DEG)
        self.step += 1
        self.samples_per_ray = float(n) / B
        if self.prunes_now():
            self.occupied = self.update_occupancy()
        self.losses.append(mse)
        return mse

    def close(self) -> None:
        """Stop the part threads (field.step_threads)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None


def fit_frame_poses(model: FieldModel, poses: PoseCorrections, frame: torch.Tensor, dirs_cam: torch.Tensor,
                    rgb: torch.Tensor, weight: torch.Tensor, iterations: int, n_rays: int, lr_translation: float,
                    lr_rotation: float, generator: torch.Generator, shared: bool = True,
                    limits: tuple[float, float] | None = None, appearance: bool = False,
                    pose: bool = True) -> tuple[float, float]:
    """Fit the per-frame corrections of ``poses`` (and, with ``shared``, the shared one; with
    ``appearance``, each image's exposure; ``pose=False``: the exposure alone) to the rays
    ``frame`` / ``dirs_cam`` / ``rgb`` (float in [0, 1]) with the field held still: each iteration
    draws ``n_rays`` rays with probability ``weight`` (Adam; the pose learning rates decay to a
    tenth). Returns the photometric error of a fixed check set of rays before and after."""
    m = model
    groups: list[dict[str, Any]] = []
    if pose:
        groups += [{"params": [poses.rho] + ([poses.rho_shared] if shared else []), "lr": lr_translation,
                    "lr0": lr_translation},
                   {"params": [poses.phi] + ([poses.phi_shared] if shared else []), "lr": lr_rotation,
                    "lr0": lr_rotation}]
    if appearance:  # a held-out image's exposure is its own, as its pose error is
        groups.append({"params": [poses.gain, poses.bias], "lr": 1e-2})
    params = [p for g in groups for p in g["params"]]
    opt = _adam(groups)
    grids = [p for p in m.parameters() if p.requires_grad]
    for p in grids:
        p.requires_grad_(False)  # only the poses learn: no gradient work for the grids

    def loss_on(idx: torch.Tensor) -> torch.Tensor:
        R, t = poses.rotation_translation()
        fr = frame[idx]
        d = (R[fr] @ dirs_cam[idx][:, :, None])[:, :, 0]
        out = m.render(RayBundle(t[fr], d), colour=True)
        pred = poses.appearance(out["rgb"], fr) if appearance else out["rgb"]
        return ((pred - rgb[idx]) ** 2).mean()

    check = torch.multinomial(weight, min(n_rays, 1 << 15), replacement=True, generator=generator)
    try:
        with torch.enable_grad():
            with torch.no_grad():
                before = float(loss_on(check))
            for k in range(iterations):
                scale = 0.1 ** (k / max(iterations - 1, 1))
                for g in opt.param_groups:
                    if "lr0" in g:
                        g["lr"] = g["lr0"] * scale
                idx = torch.multinomial(weight, n_rays, replacement=True, generator=generator)
                opt.zero_grad(set_to_none=True)
                loss_on(idx).backward()
                opt.step()
                if limits is not None:
                    poses.clamp_(*limits)
            with torch.no_grad():
                after = float(loss_on(check))
    finally:
        for p in grids:
            p.requires_grad_(True)
        for p in params:
            p.grad = None
    return before, after


def frame_weights(frame: torch.Tensor, texture: torch.Tensor | None, n_frames: int) -> torch.Tensor:
    """Sampling weights of rays: every frame draws the same share, its textured rays first (a
    pose is read from edges and print, not from flat paint)."""
    w = (texture if texture is not None else torch.ones(frame.shape[0], device=frame.device)).float() + 1.0
    per_frame = torch.zeros(n_frames, device=frame.device).index_add_(0, frame, w)
    return w / per_frame[frame]


def align_poses(tr: _Trainer, iterations: int, rays_per_frame: int, lr_translation: float,
                lr_rotation: float) -> dict[str, Any]:
    """One pose alignment round: the field held still, every frame's correction (and the shared
    one) is fitted to ``rays_per_frame`` of its own rays per iteration (:func:`fit_frame_poses`).
    In joint training a frame owns ~batch / frames rays of a step, too few for a clean gradient
    of its six numbers; here each frame gets its own batch. Keeps the result only if it lowered
    the photometric error; returns the error before and after and whether it was kept."""
    rays, poses, c = tr.rays, tr.poses, tr.cfg
    w = frame_weights(rays.frame, rays.texture, int(poses.nominal.shape[0]))
    n = int(torch.unique(rays.frame).numel()) * rays_per_frame
    before_state = _get_poses(poses)
    before, after = fit_frame_poses(tr.model, poses, rays.frame, rays.dirs_cam, rays.rgb.float() / 255.0, w,
                                    iterations, n, lr_translation, lr_rotation, tr.gen,
                                    limits=(c.max_pose_translation, c.max_pose_rotation_deg * DEG),
                                    appearance=c.appearance)
    kept = after < before
    if not kept:
        _set_poses(poses, before_state)
    return {"loss_before": before, "loss_after": after, "kept": kept}


def _get_poses(p: PoseCorrections) -> dict[str, torch.Tensor]:
    return {k: getattr(p, k).detach().cpu().clone() for k in ("rho", "phi", "rho_shared", "phi_shared", "gain",
                                                                "bias")}


def _set_poses(p: PoseCorrections, st: dict[str, torch.Tensor]) -> None:
    with torch.no_grad():
        for k, v in st.items():
            getattr(p, k).copy_(v.to(p.rho.device))


def _split(n: int, every: int) -> tuple[list[int], list[int]]:
    if every <= 0 or n < 3:
        return list(range(n)), []
    hold = [i for i in range(n) if i % every == every // 2]
    return [i for i in range(n) if i not in hold], hold


def _load_truth(root: Path) -> dict[str, Any] | None:
    p = root / "truth.json"
    if not p.is_file():
        return None
    import json

    try:
        return json.loads(p.read_text())
    except Exception:
        return None


def _truth_cameras(dataset: Dataset, truth: dict | None) -> dict[int, np.ndarray]:
    """Frame index → TRUE base_T_cam, matched by view index."""
    if not truth:
        return {}
    by_view = {int(c["view_index"]): np.asarray(c["base_T_cam"], float) for c in truth.get("cameras", [])}
    out = {}
    for i, f in enumerate(dataset.frames):
        v = f.view_index if f.view_index is not None else i
        if v in by_view:
            out[i] = by_view[v]
    return out


def _pose_errors(poses: np.ndarray, truth_cams: dict[int, np.ndarray], frames: list[int],
                 box: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, float] | None:
    """Camera pose errors against the truth: translation (mm) and rotation (deg), and with ``box``
    (the field's) ``workspace_mm``: how far a 5×5×3 grid of the box moves in each camera's frame,
    which is the error the images see (a camera's sideways offset and a small turn of it move the
    workspace alike, and the refinement corrects that sum)."""
    errs = [pose_error(poses[i], truth_cams[i]) for i in frames if i in truth_cams]
    if not errs:
        return None
    e = np.asarray(errs)
    out = {"translation_mm_median": float(np.median(e[:, 0])), "translation_mm_mean": float(e[:, 0].mean()),
           "rotation_deg_median": float(np.median(e[:, 1])), "rotation_deg_mean": float(e[:, 1].mean())}
    # what the images can see: the errors once the one motion common to every frame is removed,
    # rigid (the measure) and with a common scale too (an arm's link lengths: the realistic
    # suite's nominal poses are ~0.4 % too close to the scan centre, which no image can tell)
    ks = [i for i in frames if i in truth_cams]
    if len(ks) >= 3:
        P, T = np.stack([poses[i] for i in ks]), np.stack([truth_cams[i] for i in ks])
        for name, scaled in (("rigid", False), ("similarity", True)):
            G = common_motion(P, T, scale=scaled)
            a = np.asarray([pose_error(p, t) for p, t in zip(apply_motion(G, P), T)])
            out[f"{name}_translation_mm_median"] = float(np.median(a[:, 0]))
            out[f"{name}_rotation_deg_median"] = float(np.median(a[:, 1]))
        out["common_scale"] = float(np.cbrt(np.linalg.det(G[:3, :3])))   # the similarity's
    if box is not None:
        lo, hi = (np.asarray(b, float) for b in box)
        axes = [np.linspace(lo[k], hi[k], n) for k, n in enumerate((5, 5, 3))]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        H = np.c_[grid, np.ones(len(grid))].T
        ws = [np.linalg.norm((np.linalg.inv(poses[i]) @ H)[:3] - (np.linalg.inv(truth_cams[i]) @ H)[:3], axis=0).mean()
              for i in frames if i in truth_cams]
        out["workspace_mm_median"] = 1000.0 * float(np.median(ws))
    return out


class _HoldOut:
    """Held-out views at a low resolution, for PSNR (their pose corrections are predicted from
    the nearest trained views). Periodic checks use a fixed random subset of the pixels (an
    unbiased estimate at a fraction of the cost: a full check of 8 views at 160×120 took ~40 s
    on the loaded 2-core machine before pruning); the final figure uses them all."""

    def __init__(self, dataset: Dataset, frames: list[int], factor: int, device: torch.device, seed: int = 0):
        self.frames = frames
        self.align = (0, 64, 2e-4, 1e-3)  # iterations, rays per frame, learning rates (set by train_field)
        self.appearance = False  # fit each held-out image's exposure too (field.appearance)
        fr_l, d_l, c_l, t_l = [], [], [], []
        for k, i in enumerate(frames):
            f = dataset.frames[i]
            K = intrinsics_at(f.intrinsics, factor)
            try:
                img = downscale_image(dataset.image(i), factor)
            except (FileNotFoundError, ValueError) as e:
                raise DatasetError(str(e)) from None
            d = torch.from_numpy(camera_dirs(K))
            fr_l.append(torch.full((d.shape[0],), k, dtype=torch.long))
            d_l.append(d)
            c_l.append(torch.from_numpy(img[:K.height, :K.width].reshape(-1, 3).copy()).float() / 255)
            t_l.append(torch.from_numpy(texture_magnitude(img[:K.height, :K.width]).reshape(-1)))
        self.own: dict[str, torch.Tensor] | None = None  # the held-out frames' own corrections, warm-started
        if frames:
            self.frame = torch.cat(fr_l).to(device)
            self.dirs = torch.cat(d_l).to(device)
            self.rgb = torch.cat(c_l).to(device)
            self.weight = frame_weights(self.frame, torch.cat(t_l).to(device), len(frames))
            g = torch.Generator().manual_seed(seed)
            self.subset = torch.randperm(self.frame.shape[0], generator=g)[:16384].to(device)

    @torch.no_grad()
    def psnr(self, model: FieldModel, poses: PoseCorrections, train_frames: list[int],
             full: bool = False) -> float | None:
        if not self.frames:
            return None
        nom = poses.nominal.cpu().numpy()
        rho, phi = predict_corrections(nom[train_frames, :3, 3], poses.rho[train_frames].cpu().numpy(),
                                       poses.phi[train_frames].cpu().numpy(), nom[self.frames, :3, 3])
        tmp = PoseCorrections(nom[self.frames], device=model.device)
        tmp.rho.data.copy_(torch.from_numpy(rho).float())
        tmp.phi.data.copy_(torch.from_numpy(phi).float())
        tmp.rho_shared.data.copy_(poses.rho_shared)
        tmp.phi_shared.data.copy_(poses.phi_shared)
        iters, per_frame, lr_t, lr_r = self.align
        align_pose = iters > 0
        if self.appearance and not align_pose:
            iters = 20  # the exposure alone: the poses stay as predicted
        if iters > 0:
            # test-time alignment: a held-out frame's own error is random, so a correction
            # predicted from its neighbours cannot find it; without this the held-out PSNR falls
            # as the trained frames' poses improve, and the guardrail takes that for divergence
            if self.own is not None:
                for k, v in self.own.items():
                    getattr(tmp, k).data.copy_(v)
            g = torch.Generator(device=model.device).manual_seed(len(self.frames))
            fit_frame_poses(model, tmp, self.frame, self.dirs, self.rgb, self.weight, iters,
                            per_frame * len(self.frames), lr_t, lr_r, g, shared=False, appearance=self.appearance,
                            pose=align_pose)
            self.own = {k: getattr(tmp, k).detach().clone() for k in ("rho", "phi", "gain", "bias")}
        R, t = tmp.rotation_translation()
        sel = torch.arange(self.frame.shape[0], device=model.device) if full else self.subset
        se, n = 0.0, 0
        for s in range(0, sel.shape[0], 1 << 13):
            idx = sel[s:s + (1 << 13)]
            fr = self.frame[idx]
            d = (R[fr] @ self.dirs[idx][:, :, None])[:, :, 0]
            r = model.render(RayBundle(t[fr], d))
            ok = r["on_table"]
            rgb = tmp.appearance(r["rgb"], fr) if self.appearance else r["rgb"]
            se += float(((rgb[ok] - self.rgb[idx][ok]) ** 2).sum())
            n += int(ok.sum()) * 3
        return _psnr(se / max(n, 1))


def _default_box(poses: np.ndarray, cfg: FieldConfig) -> tuple[np.ndarray, np.ndarray]:
    c = scan_centre(poses, cfg.table_z)
    h = cfg.half_extent_xy
    return (np.array([c[0] - h, c[1] - h, cfg.table_z]), np.array([c[0] + h, c[1] + h, cfg.table_z + cfg.height]))


def _check_region(region) -> tuple[np.ndarray, np.ndarray]:
    from fitngp.errors import InputError

    try:
        lo, hi = (np.asarray(region[0], float), np.asarray(region[1], float))
    except Exception:
        raise InputError("region: expected (box_min, box_max), 3 numbers each, m") from None
    if lo.shape != (3,) or hi.shape != (3,) or np.any(hi <= lo):
        raise InputError("region: expected box_min < box_max, 3 numbers each, m")
    return lo, hi


def train_field(dataset: Dataset, config: FieldConfig, out_dir: str | Path, progress: ProgressFn | None = None,
                should_stop: Callable[[], bool] | None = None, region=None, resume: bool = False,
                keep_snapshots: list | None = None,
                before_checkpoint: Callable[[int], None] | None = None,
                intake: ViewIntake | None = None) -> tuple[Field, dict[str, Any]]:
    """Train the field on ``dataset`` for ``config.max_steps`` global steps (and
    ``config.local_steps`` per local field), within the wall-clock cap ``config.budget_s``.

    The step budget makes the field the same on a fast and on a busy machine (same seed, same
    device ⇒ same field); the cap only guards against a machine too slow for it, and when it ends
    training first the report's ``stopped_by`` is ``time_cap`` (the quality gates then fail the job).

    ``region``: optional ``(box_min, box_max)`` (base, m) of the field's box; by default a box
    of ``half_extent_xy`` around the point the cameras look at, from the table plane up to
    ``height``. ``should_stop()`` → True ends training early, with a checkpoint. ``resume``
    continues from ``out_dir/field.pt`` (elapsed time and steps count toward the budgets).

    Writes into ``out_dir``: ``field.pt`` + ``field.json`` (the checkpoint, :func:`load_field`),
    ``transforms_refined.json`` (the dataset with refined poses), ``pose_corrections.json``
    (per frame, mm / deg) and ``report.json``. Returns the field and the report.

    ``keep_snapshots`` (benchmarks): a list that receives, at each held-out evaluation, a dict
    with ``elapsed``, ``step``, ``psnr``, ``model`` (a state for ``FieldModel.load_grid_state``).

    The checkpoint is written at each held-out evaluation, after each local field (a resume keeps
    the local fields that finished and trains only the rest) and at the end.
    ``before_checkpoint(step)`` runs before each write (the simulated cell injects its faults there).

    ``intake`` (:mod:`fitngp.fitting.field.stream`): train while the scan runs; ``dataset`` is
    then ignored, training starts on the intake's first ``stream_min_views`` views and takes
    each new one in as it lands (no resume: a streamed field starts afresh).
    """
    threads = torch.get_num_threads()
    try:
        return _train_field(dataset, config, out_dir, progress, should_stop, region, resume, keep_snapshots,
                            before_checkpoint, intake)
    finally:
        # field.threads is the field's: the fit after it in the same process gets the threads it had
        # (the job's fit ran on one thread after a field of one: optimise 4.3 s against 2.5 s on two)
        torch.set_num_threads(threads)


def _train_field(dataset: Dataset, config: FieldConfig, out_dir: str | Path, progress: ProgressFn | None,
                 should_stop: Callable[[], bool] | None, region, resume: bool, keep_snapshots: list | None,
                 before_checkpoint: Callable[[int], None] | None,
                 intake: ViewIntake | None) -> tuple[Field, dict[str, Any]]:
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    if intake is not None:
        dataset = intake.wait_for(max(2, config.stream_min_views), should_stop)
        resume = False
    if len(dataset) < 2:
        raise DatasetError(f"{dataset.root}: need at least 2 frames to train a field, found {len(dataset)}")
    cfg = config
    dev = resolve_device(cfg.device)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    # streaming: one pose slot per view the scan will deliver (identity until it lands)
    nominal = dataset.poses() if intake is None else padded_poses(dataset, intake.expected)
    box_min, box_max = _check_region(region) if region is not None else _default_box(dataset.poses(), cfg)
    box_min = box_min.copy()
    box_min[2] = max(box_min[2], cfg.table_z) if region is None else box_min[2]
    if intake is not None:
        intake.landed_at.append((0, len(dataset)))
    train_all, hold_all = _split(len(nominal), cfg.holdout_every)
    if intake is not None:
        # streaming: a view is held out by its view index where it has one (the scan's; the
        # dataset's own order once all have landed), so the same views as after the scan
        every = cfg.holdout_every if len(nominal) >= 3 else 0   # as _split

        def held(i: int) -> bool:
            vi = dataset.frames[i].view_index
            return every > 0 and (vi if vi is not None else i) % every == every // 2

        hold_all = [i for i in range(len(dataset)) if held(i)]
        train_all = [i for i in range(len(dataset)) if not held(i)]
    train_frames = [i for i in train_all if i < len(dataset)]
    hold_frames = [i for i in hold_all if i < len(dataset)]
    images: dict = {}
    rays = box_rays(dataset, train_frames, nominal, box_min, box_max, cfg.downscale, dev, images=images)
    hold = _HoldOut(dataset, hold_frames, cfg.eval_downscale, dev)
    if cfg.refine_poses and cfg.per_frame_lr_scale > 0 or cfg.pose_align_at:
        hold.align = (cfg.holdout_align_iterations, 64, cfg.pose_align_lr_translation, cfg.pose_align_lr_rotation)
    hold.appearance = cfg.appearance
    truth = _load_truth(dataset.root)
    truth_cams = _truth_cameras(dataset, truth)

    model = FieldModel(box_min, box_max, cfg.voxel_schedule[0], cfg.colour_voxel_ratio, cfg.colour_features,
                       cfg.table_texel, cfg.density_scale, cfg.step_ratio, device=dev,
                       density_init=cfg.density_init)
    poses = PoseCorrections(nominal, device=dev)
    local_frac = cfg.local_budget_fraction if cfg.local_fields else 0.0
    global_budget = cfg.budget_s * (1.0 - local_frac)
    tr = _Trainer(model, rays, poses, cfg, tuple(cfg.voxel_schedule), tuple(cfg.schedule_at), cfg.refine_poses,
                  cfg.seed, dev, step_threads=cfg.step_threads)
    state: dict[str, Any] = {"elapsed": 0.0, "rollbacks": 0, "events": [], "best_psnr": None, "phase": "global",
                             "pose_lr_scale": 1.0, "refine": cfg.refine_poses, "psnr_history": []}
    restored: list[tuple[FieldModel, dict[str, Any]]] = []
    restored_loop: dict[str, Any] | None = None
    if resume and (out_dir / "field.pt").is_file():
        doc = read_checkpoint(out_dir)
        ts = doc.get("train_state")
        if ts is None:
            raise DatasetError(f"{out_dir}: checkpoint has no training state to resume")
        model.load_grid_state(doc["model"]["state"])
        _set_poses(poses, ts["poses"])
        tr.step = int(ts["step"])
        tr.level = cfg.voxel_schedule.index(model.voxel) if model.voxel in cfg.voxel_schedule else 0
        tr.opt = _make_optimiser(model, cfg)
        state.update({k: ts[k] for k in ("elapsed", "rollbacks", "events", "best_psnr", "pose_lr_scale", "refine",
                                         "psnr_history") if k in ts})
        tr.refine = bool(state["refine"])
        tr.pose_lr_scale = float(state["pose_lr_scale"])
        tr.pose_opt = tr._pose_opt()
        exact = ts.get("exact")
        restored_loop = None if exact is None else exact["loop"]
        if exact is not None:  # the trainer as it was: the resumed field equals an uninterrupted one
            _set_trainer_state(tr, exact)
        else:
            tr.occupied = model.update_occupancy(cfg.occupancy_threshold)
        state["events"].append({"step": tr.step, "event": "resumed"})
        # the local fields that finished before the interruption: kept, not trained again
        for d, lrep in zip(doc.get("locals", []), ts.get("local_fields", [])):
            if lrep.get("stopped_by") == "stopped":
                break
            restored.append((model_from_spec(d["spec"], d["state"], dev), lrep))
    elapsed0 = float(state["elapsed"])

    def elapsed() -> float:
        return elapsed0 + time.perf_counter() - t_start

    def save(final: bool = False) -> None:
        if before_checkpoint is not None:
            before_checkpoint(tr.step)
        f = Field(model, [], {"phase": "global", "step": tr.step}, poses.refined())
        loop = {"loss_ema": loss_ema, "last_eval_step": last_eval_step, "grace_until": grace_until,
                "snapshot": snapshot, "snapshot_has_pose_steps": snapshot_has_pose_steps, "align_next": align_next}
        ts = {"step": tr.step, "poses": _get_poses(poses),
              **{k: state[k] for k in ("rollbacks", "events", "best_psnr", "pose_lr_scale", "refine",
                                        "psnr_history")}, "elapsed": elapsed(), "exact": _trainer_state(tr, loop)}
        f.save(out_dir, {"train_state": ts})

    snapshot: dict[str, Any] | None = None
    snapshot_has_pose_steps = False
    last_eval = time.perf_counter()
    last_eval_step = tr.step
    grace_until = 0  # after a resolution change the held-out PSNR dips while the finer grid learns
    loss_ema = None
    stopped_by = "max_steps"
    psnr = state["best_psnr"]
    t_loop0 = time.perf_counter()
    steps0 = tr.step
    align_next = sum(1 for a in cfg.pose_align_at if tr.step / cfg.max_steps > a)  # a resumed run skips done rounds
    if restored_loop is not None:
        loss_ema, last_eval_step, grace_until = (restored_loop["loss_ema"], restored_loop["last_eval_step"],
                                                 restored_loop["grace_until"])
        snapshot, snapshot_has_pose_steps = restored_loop["snapshot"], restored_loop["snapshot_has_pose_steps"]
        align_next = restored_loop["align_next"]
    samples_total = 0.0
    last_checkpoint = tr.step
    streaming = intake is not None

    def take_in() -> None:
        # the views that landed since the last look: their rays join the table, held-out ones
        # the PSNR check, and (per-frame refinement on) each new pose is aligned to the field
        nonlocal dataset, rays, hold, train_frames, hold_frames, streaming
        assert intake is not None
        done = intake.finished()
        ds = intake.poll()
        if len(ds) > len(dataset):
            new = list(range(len(dataset), min(len(ds), len(nominal))))
            dataset = ds
            nominal[new] = ds.poses()[new]
            poses.nominal[new] = torch.as_tensor(nominal[new], dtype=torch.float32, device=dev)
            new_hold = [i for i in new if held(i)]
            new_train = [i for i in new if not held(i)]
            if new_train:
                tr.mark_seen(dataset, new_train, nominal)
                tr.rays = rays = concat_rays(rays, box_rays(dataset, new_train, nominal, box_min, box_max,
                                                            cfg.downscale, dev, images=images))
                train_frames = train_frames + new_train
                if (tr.refine and cfg.stream_align_iterations > 0 and tr.step >= cfg.pose_start * cfg.max_steps
                        and (cfg.per_frame_lr_scale > 0 or cfg.pose_align_at)):
                    res = align_new_frames(tr, new_train, cfg.stream_align_iterations, cfg.pose_align_rays,
                                           cfg.pose_align_lr_translation, cfg.pose_align_lr_rotation)
                    state["events"].append({"step": tr.step, "event": "stream_align", **res})
            if new_hold:
                hold_frames = hold_frames + new_hold
                align, appearance = hold.align, hold.appearance
                hold = _HoldOut(dataset, hold_frames, cfg.eval_downscale, dev)
                hold.align, hold.appearance = align, appearance
            intake.landed_at.append((tr.step, len(dataset)))
        if done:
            streaming = False
            tr.scan_open = False

    expected = intake.expected if intake is not None else len(dataset)
    if streaming:
        tr.scan_open = True
        tr.seen = SeenCells(model.box_min, model.box_max)
        tr.mark_seen(dataset, train_frames, nominal)
    while True:
        if streaming:
            if tr.step % cfg.stream_poll_steps == 0:
                take_in()
            # pacing: with part of the views in, only that part of the steps (stream.py)
            while streaming and tr.step >= step_cap(cfg.max_steps, cfg.stream_lead, len(dataset), expected):
                if should_stop is not None and should_stop():
                    break
                time.sleep(0.05)
                take_in()
        # every schedule (resolution, pose windows, alignment rounds) follows the steps alone, so
        # the same seed gives the same field on a fast or a busy machine; the wall-clock cap only
        # ends training, and when it ends it first the field is starved and the report says so
        frac = tr.step / cfg.max_steps
        if frac >= 1.0 or global_budget <= 0 or elapsed() >= global_budget:
            stopped_by = "time_cap" if tr.step < cfg.max_steps else "max_steps"
            break
        if should_stop is not None and should_stop():
            stopped_by = "stopped"
            save()  # the trainer at this step: a resume continues exactly here
            break
        if tr.set_level(frac) and tr.step > 0:
            # a new resolution: the PSNR baseline starts again here; the rollback snapshot takes
            # the new grids but keeps the last poses known to be good
            if snapshot is not None:
                snapshot = {"model": copy.deepcopy(model.grid_state()), "level": tr.level,
                            "poses": snapshot["poses"] if snapshot_has_pose_steps else _get_poses(poses)}
            state["best_psnr"] = None
            grace_until = tr.step + cfg.voxel_grace_steps
            state["events"].append({"step": tr.step, "event": "voxel", "voxel_m": model.voxel})
        if tr.refine and align_next < len(cfg.pose_align_at) and frac >= cfg.pose_align_at[align_next]:
            res = align_poses(tr, cfg.pose_align_iterations, cfg.pose_align_rays, cfg.pose_align_lr_translation,
                              cfg.pose_align_lr_rotation)
            align_next += 1
            state["events"].append({"step": tr.step, "event": "pose_align", **res})
            snapshot_has_pose_steps = snapshot_has_pose_steps or res["kept"]
        pose_was_on = tr.pose_only(frac) or (tr.refine and cfg.pose_start <= frac < cfg.pose_stop
                                             and tr.step >= cfg.warmup_steps)
        loss = tr.train_step(frac)
        samples_total += tr.samples_per_ray * min(cfg.batch_rays, len(rays))
        if pose_was_on:
            snapshot_has_pose_steps = True
        spike = False
        if not math.isfinite(loss):
            spike = True
        elif loss_ema is None:
            loss_ema = loss
        else:
            spike = pose_was_on and loss > 3.0 * loss_ema and tr.step > cfg.warmup_steps + 20
            loss_ema = 0.95 * loss_ema + 0.05 * loss
        if progress is not None and tr.step % 10 == 0:
            progress(FieldProgress("global", tr.step, cfg.max_steps, loss, psnr, elapsed(), tr.samples_per_ray,
                                   tr.occupied))
        due = (tr.step - last_eval_step >= cfg.eval_every_steps if cfg.eval_every_steps > 0
               else time.perf_counter() - last_eval >= cfg.eval_every_s)
        if spike or due:
            last_eval = time.perf_counter()
            last_eval_step = tr.step
            psnr = hold.psnr(model, poses, train_frames) if hold.frames else _psnr(float(np.mean(tr.losses[-50:])))
            state["psnr_history"].append([round(elapsed(), 2), tr.step, psnr])
            settling = tr.step < grace_until and not spike
            best = state["best_psnr"]
            saturated = tr.refine and poses.saturation(cfg.max_pose_translation,
                                                       cfg.max_pose_rotation_deg * DEG) > 0.5
            if not settling:  # after a resolution change: no baseline and no rollback while the new grid learns
                if (snapshot is not None and snapshot_has_pose_steps
                        and (saturated or spike or (best is not None and psnr < best - cfg.rollback_psnr_drop))):
                    # guardrail: pose refinement made the held-out views worse → restore and slow down
                    model.load_grid_state(snapshot["model"])
                    _set_poses(poses, snapshot["poses"])
                    tr.level = snapshot["level"]
                    tr.opt = _make_optimiser(model, cfg)
                    tr.occupied = tr.update_occupancy()
                    state["rollbacks"] += 1
                    tr.pose_lr_scale *= 0.1
                    state["pose_lr_scale"] = tr.pose_lr_scale
                    if state["rollbacks"] >= 2:
                        tr.refine = False
                        state["refine"] = False
                    tr.pose_opt = tr._pose_opt()
                    state["events"].append({"step": tr.step, "event": "pose_rollback", "psnr": psnr, "best_psnr": best,
                                            "loss_spike": bool(spike), "clamp_saturated": bool(saturated),
                                            "pose_refinement_on": tr.refine})
                    loss_ema = None
                    snapshot_has_pose_steps = False
                    psnr = best if best is not None else psnr
                elif best is None and snapshot is not None and snapshot_has_pose_steps:
                    state["best_psnr"] = psnr  # first check at a new resolution: baseline only
                elif best is None or psnr >= best:
                    state["best_psnr"] = psnr
                    snapshot = {"model": copy.deepcopy(model.grid_state()), "poses": _get_poses(poses),
                                "level": tr.level}
                    snapshot_has_pose_steps = False
            if progress is not None:
                progress(FieldProgress("global", tr.step, cfg.max_steps, loss, psnr, elapsed(), tr.samples_per_ray,
                                       tr.occupied))
            if keep_snapshots is not None:
                keep_snapshots.append({"elapsed": elapsed(), "step": tr.step, "psnr": psnr,
                                       "samples": samples_total, "model": copy.deepcopy(model.grid_state()),
                                       "poses": _get_poses(poses)})
            if cfg.checkpoint_every_steps == 0 or tr.step - last_checkpoint >= cfg.checkpoint_every_steps:
                save()  # each write costs ~0.25 s on 2 cores: every 50 steps it was 3 % of the job
                last_checkpoint = tr.step
    global_time = time.perf_counter() - t_loop0
    global_steps = tr.step - steps0
    if intake is not None and streaming and stopped_by != "stopped":
        intake.wait_for(intake.expected, should_stop)
        take_in()
    final_psnr = hold.psnr(model, poses, train_frames)
    best = state["best_psnr"]
    if (snapshot is not None and snapshot_has_pose_steps and best is not None and final_psnr is not None
            and final_psnr < best - cfg.rollback_psnr_drop):
        model.load_grid_state(snapshot["model"])
        _set_poses(poses, snapshot["poses"])
        state["rollbacks"] += 1
        state["events"].append({"step": tr.step, "event": "pose_rollback", "psnr": final_psnr, "best_psnr": best})
    if intake is not None:
        # the frames back in the dataset's own order (the scan's writer sorts them by view index;
        # the trainer kept them in landing order), fewer slots where fewer views came
        dataset, order = intake.canonical()
        poses, rays, to_frame = reorder_frames(poses, rays, order)
        tr.poses, tr.rays = poses, rays
        nominal = dataset.poses()
        train_frames = sorted(to_frame[i] for i in train_frames)
        hold_frames = sorted(to_frame[i] for i in hold_frames)
        align, appearance = hold.align, hold.appearance
        hold = _HoldOut(dataset, hold_frames, cfg.eval_downscale, dev)
        hold.align, hold.appearance = align, appearance
        truth_cams = _truth_cameras(dataset, _load_truth(dataset.root))
        # keys (frame, factor) and ("texture", frame, factor) (data.box_rays): the frame is k[-2]
        images = {(*k[:-2], to_frame[k[-2]], k[-1]): v for k, v in images.items() if to_frame[k[-2]] >= 0}
    tr.close()
    model.update_occupancy(cfg.occupancy_threshold, dilate=False)
    final_psnr = hold.psnr(model, poses, train_frames, full=True)
    refined = poses.refined()
    field = Field(model, [], {"phase": "global", "step": tr.step}, refined)

    # ---- local fields around what the global field found
    local_reports: list[dict[str, Any]] = []
    if cfg.local_fields and stopped_by != "stopped" and cfg.max_local_fields > 0:
        boxes = propose_boxes(field, cfg)
        if boxes:
            # decode the full-resolution images once, not inside the first local field's budget
            for i in train_frames:
                if (i, 1) not in images:
                    try:
                        images[(i, 1)] = dataset.image(i)
                    except (FileNotFoundError, ValueError) as e:
                        raise DatasetError(str(e)) from None
                if ("texture", i, 1) not in images:   # here, not twice in two fields training at once
                    images[("texture", i, 1)] = texture_magnitude(images[(i, 1)]).reshape(-1)
        if boxes and (cfg.budget_s - elapsed() > 2.0 or restored):
            def checkpoint() -> None:  # one per local field, in box order: a resume keeps the ones done
                if before_checkpoint is not None:
                    before_checkpoint(tr.step)
                ts = {"step": tr.step, "poses": _get_poses(poses), "local_fields": local_reports,
                      **{k: state[k] for k in ("rollbacks", "events", "best_psnr", "pose_lr_scale", "refine",
                                                "psnr_history")}, "elapsed": elapsed()}
                field.save(out_dir, {"train_state": ts})

            exposures = (poses.gain.detach(), poses.bias.detach()) if cfg.appearance else None
            if _train_local_fields(dataset, boxes, restored, field, local_reports, cfg, refined, model, exposures,
                                   train_frames, images, progress, elapsed, should_stop, checkpoint):
                stopped_by = "stopped"

    # ---- outputs
    report: dict[str, Any] = {
        "device": str(dev), "stopped_by": stopped_by, "elapsed_s": round(elapsed(), 2), "steps": tr.step,
        "box_min": box_min.tolist(), "box_max": box_max.tolist(), "voxel_m": model.voxel,
        "train_frames": len(train_frames), "held_out_frames": len(hold_frames), "train_rays": len(rays),
        "held_out_psnr": final_psnr, "psnr_history": state["psnr_history"],
        "rays_per_s": round(global_steps * min(cfg.batch_rays, len(rays)) / max(global_time, 1e-9), 1),
        "samples_per_s": round(samples_total / max(global_time, 1e-9), 1),
        "samples_per_ray": round(tr.samples_per_ray, 2), "occupied_fraction": float(model.occupancy.float().mean()),
        "pose_refinement": {"enabled": cfg.refine_poses, "active_at_end": tr.refine, "rollbacks": state["rollbacks"],
                            "events": state["events"]},
        "local_fields": local_reports, "config": asdict(cfg),
    }
    if intake is not None:
        report["stream"] = {"views_at_start": intake.landed_at[0][1],
                            "expected": intake.expected, "landed": [list(x) for x in intake.landed_at]}
    tmm, rdeg = poses.sizes()
    report["pose_refinement"]["correction_translation_mm_median"] = float(np.median(tmm[train_frames]))
    report["pose_refinement"]["correction_rotation_deg_median"] = float(np.median(rdeg[train_frames]))
    st_mm, sr_deg = poses.shared_size()
    report["pose_refinement"]["shared_correction_translation_mm"] = st_mm
    report["pose_refinement"]["shared_correction_rotation_deg"] = sr_deg
    if truth_cams:
        report["camera_error_before"] = _pose_errors(nominal, truth_cams, train_frames, (box_min, box_max))
        report["camera_error_after"] = _pose_errors(refined, truth_cams, train_frames, (box_min, box_max))
    field.meta = {"phase": "done", "steps": tr.step, "held_out_psnr": final_psnr, "dataset": str(dataset.root)}
    if stopped_by == "stopped" and not field.local_models:
        # stopped in the global phase: field.pt keeps the trainer's state at the stop (save() above)
        atomic_write_json(out_dir / "report.json", report)
        return field, report
    if before_checkpoint is not None:
        before_checkpoint(tr.step)
    save_final(field, dataset, out_dir, poses, train_frames, report, state, tr.step, elapsed())
    return field, report


def local_workers(cfg: FieldConfig, device: torch.device, n: int) -> int:
    """How many local fields train at once (``field.local_workers``; 0 = auto: on a CPU the cores
    over ``field.threads`` torch threads each, one where those are all cores, at most 4; on a GPU
    one), never more than there are fields to train."""
    k = int(cfg.local_workers)
    if k <= 0:
        if device.type != "cpu":
            k = 1
        else:
            cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
            k = min(4, cores // cfg.threads) if cfg.threads > 0 else 1
    return max(1, min(k, n))


def _train_local_fields(dataset: Dataset, boxes: list, restored: list, field: Field, reports: list[dict[str, Any]],
                        cfg: FieldConfig, poses: np.ndarray, init_from: FieldModel,
                        appearance: tuple[torch.Tensor, torch.Tensor] | None, frames: list[int], images: dict,
                        progress: ProgressFn | None, elapsed: Callable[[], float],
                        should_stop: Callable[[], bool] | None, checkpoint: Callable[[], None]) -> bool:
    """Train a local field in each of ``boxes``, :func:`local_workers` at once, each on its own
    thread (the ops release the interpreter: two on two cores trained four fields in 11.6 s
    against 21.0 s one after another, the same fields); True where a stop ended them.

    ``restored``: (model, report) of the fields a resumed run had finished, a prefix of the boxes
    where they are the same boxes (kept, not trained again). The fields join ``field`` and
    ``reports`` in box order, a checkpoint after each, so a resume finds a prefix again. The
    budget left is split evenly over the fields, times the workers. Progress reads as one field
    after another (``local i/n`` and its steps: the steps of all fields so far, so the bar never
    steps back while two train)."""
    todo: list[int] = []
    for bi, (lo, hi) in enumerate(boxes):
        done_box = restored[0][1] if restored and not todo else None
        if done_box and np.allclose(done_box["box_min"], lo) and np.allclose(done_box["box_max"], hi):
            lm, rep = restored.pop(0)  # finished before a resume
            field.local_models.append(lm)
            reports.append(rep)
        else:
            todo.append(bi)  # the boxes differ from the interrupted run's from here: train the rest anew
    if not todo:
        return False
    workers = local_workers(cfg, init_from.device, len(todo))
    per = max(cfg.budget_s - elapsed(), 0.0) * workers / len(todo)
    abort = threading.Event()   # an error in one field: the others stop at their next step
    lock = threading.Lock()
    steps = dict.fromkeys(todo, 0)
    first = len(boxes) - len(todo)

    def stop() -> bool:
        return abort.is_set() or (should_stop is not None and should_stop())

    last: dict[int, FieldProgress] = {}

    def report(bi: int, p: FieldProgress, finished: bool = False) -> None:
        with lock:
            last[bi] = p
            steps[bi] = cfg.local_steps if finished else p.step   # a field the budget cut short counts whole
            done = sum(min(s, cfg.local_steps) for s in steps.values())
            i = min(done // cfg.local_steps, len(todo) - 1)
            if progress is not None:
                progress(replace(p, phase=f"local {first + i + 1}/{len(boxes)}", step=done - i * cfg.local_steps))

    def one(bi: int) -> tuple[FieldModel, dict[str, Any]] | None:
        if stop():
            return None
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        lo, hi = boxes[bi]
        out = train_local_field(dataset, lo, hi, cfg, poses=poses, init_from=init_from,
                                budget_s=max(1.0, min(per, cfg.budget_s - elapsed())), max_steps=cfg.local_steps,
                                appearance=appearance, frames=frames, images=images,
                                progress=lambda p: report(bi, p), phase=f"local {bi + 1}/{len(boxes)}",
                                t0=elapsed(), should_stop=stop)
        if bi in last:   # each field's end moves the bar (its steps report every 10)
            report(bi, replace(last[bi], step=out[1]["steps"], elapsed=elapsed()), finished=True)
        return out

    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="local-field")
    try:
        futures = [pool.submit(one, bi) for bi in todo]
        for fut in futures:
            out = fut.result()
            if out is None:
                return True
            lm, rep = out
            field.local_models.append(lm)
            reports.append(rep)
            if rep.get("stopped_by") == "stopped":  # the field is not finished: a resume trains it again
                return True
            checkpoint()
    finally:
        abort.set()
        pool.shutdown(wait=True, cancel_futures=True)
    return False


def _trainer_state(tr: _Trainer, loop: dict[str, Any]) -> dict[str, Any]:
    """What a resume needs beyond the grids and the poses to continue exactly as an uninterrupted
    run would: the random streams, the optimisers' moments, the pose gradients waiting for their
    update, the occupancy bookkeeping and the training loop's own state."""
    grads = {k: (None if getattr(tr.poses, k).grad is None else getattr(tr.poses, k).grad.detach().cpu().clone())
             for k in ("rho", "phi", "rho_shared", "phi_shared")}
    return {"gen": tr.gen.get_state(), "part_gens": [g.get_state() for g in tr._part_gens],
            "torch_rng": torch.get_rng_state(), "opt": tr.opt.state_dict(),
            "pose_opt": tr.pose_opt.state_dict(), "app_opt": None if tr.app_opt is None else tr.app_opt.state_dict(),
            "pose_grads": grads, "pending_pose_steps": tr._pose_grads, "level": tr.level, "pruned": tr.pruned,
            "occupied": tr.occupied, "losses": tr.losses[-50:], "loop": copy.deepcopy(loop)}


def _set_trainer_state(tr: _Trainer, st: dict[str, Any]) -> None:
    tr.gen.set_state(st["gen"])
    for g, state in zip(tr._part_gens, st.get("part_gens", [])):   # a checkpoint of as many threads
        g.set_state(state)
    torch.set_rng_state(st["torch_rng"])
    tr.opt.load_state_dict(st["opt"])
    tr.pose_opt.load_state_dict(st["pose_opt"])
    if tr.app_opt is not None and st.get("app_opt") is not None:
        tr.app_opt.load_state_dict(st["app_opt"])
    for k, g in st["pose_grads"].items():
        getattr(tr.poses, k).grad = None if g is None else g.to(tr.poses.rho.device)
    tr._pose_grads = int(st["pending_pose_steps"])
    tr.level, tr.pruned, tr.occupied = int(st["level"]), bool(st["pruned"]), float(st["occupied"])
    tr.losses = list(st["losses"])


def save_final(field: Field, dataset: Dataset, out_dir: Path, poses: PoseCorrections, train_frames: list[int],
               report: dict, state: dict, step: int, elapsed: float) -> None:
    ts = {"step": step, "poses": _get_poses(poses), "local_fields": report.get("local_fields", []),
          **{k: state[k] for k in ("rollbacks", "events", "best_psnr", "pose_lr_scale", "refine", "psnr_history")},
          "elapsed": elapsed}
    field.save(out_dir, {"train_state": ts})
    refined = poses.refined()
    write_refined_transforms(dataset, refined, out_dir / "transforms_refined.json")
    tmm, rdeg = poses.sizes()
    st_mm, sr_deg = poses.shared_size()
    atomic_write_json(out_dir / "pose_corrections.json", {"frame": "camera", "units": {"translation": "mm",
                                                                                        "rotation": "deg"},
                      "model": "base_T_cam_refined = base_T_cam · C_shared · C_frame (camera frame)",
                      "shared": {"translation_mm": st_mm, "rotation_deg": sr_deg,
                                 "rho_m": poses.rho_shared[0].tolist(), "phi_rad": poses.phi_shared[0].tolist()},
                      "frames": [{"index": i, "view_index": f.view_index, "file_path": f.file_path,
                                  "trained": i in train_frames, "translation_mm": float(tmm[i]),
                                  "rotation_deg": float(rdeg[i]),
                                  "rho_m": poses.rho[i].tolist(), "phi_rad": poses.phi[i].tolist()}
                                 for i, f in enumerate(dataset.frames)]})
    atomic_write_json(out_dir / "report.json", report)


def write_refined_transforms(dataset: Dataset, refined: np.ndarray, path: Path) -> None:
    """The dataset's transforms.json with refined poses; image paths point back at the dataset."""
    import json
    import os

    src = json.loads((dataset.root / "transforms.json").read_text())
    rel = os.path.relpath(dataset.root, path.parent)
    for i, fr in enumerate(src.get("frames", [])):
        if i < len(refined):
            fr["transform_matrix"] = cam_to_gl(refined[i]).tolist()
            fr["file_path"] = str(Path(rel) / dataset.frames[i].file_path)
    src.setdefault("fitngp", {})["poses"] = "refined by fitngp field"
    atomic_write_json(path, src)


# ---------------------------------------------------------------------------------------------
# local fields


@torch.no_grad()
def _solid_vertices(model: FieldModel) -> torch.Tensor:
    """(X, Y, Z) bool: density vertices whose opacity per voxel exceeds ½, the table layer excluded
    (the plane itself is not an object)."""
    solid = (1 - torch.exp(-model.vertex_sigma() * model.voxel)) > 0.5
    solid[:, :, 0] = False
    return solid


def propose_boxes(field: Field, cfg: FieldConfig, min_voxels: int = 8) -> list[tuple[np.ndarray, np.ndarray]]:
    """Boxes around the clusters of solid density above the table (connected components of
    cells whose opacity per voxel exceeds ½), grown so that rays that graze the object at the
    scan's lowest elevation still end on the table inside the box."""
    from scipy import ndimage

    m = field.model
    solid = _solid_vertices(m).cpu().numpy()
    lab, n = ndimage.label(solid, structure=np.ones((3, 3, 3)))
    if n == 0:
        return []
    vox = m.density.voxel.cpu().numpy()
    lo0 = m.box_min.cpu().numpy()
    hi0 = m.box_max.cpu().numpy()
    X, Y, _ = solid.shape
    boxes = []
    sizes = ndimage.sum(np.ones_like(lab), lab, index=np.arange(1, n + 1))
    for sl, size in zip(ndimage.find_objects(lab), sizes):
        if sl is None or size < min_voxels:
            continue
        if sl[0].start == 0 or sl[1].start == 0 or sl[0].stop >= X or sl[1].stop >= Y:
            continue  # touches the box's side: a border artefact or an object only partly inside
        a = np.array([sl[0].start, sl[1].start, sl[2].start]) * vox + lo0
        b = np.array([sl[0].stop - 1, sl[1].stop - 1, sl[2].stop - 1]) * vox + lo0
        top = b[2] + cfg.local_margin
        grow = max(cfg.local_margin, 1.0 * (top - m.table_z))
        lo = np.maximum(np.array([a[0] - grow, a[1] - grow, m.table_z]), lo0)
        hi = np.minimum(np.array([b[0] + grow, b[1] + grow, top]), hi0)
        if np.any(hi - lo > cfg.max_local_box):
            continue  # too big for a fine field (a box, a can): the global field serves it
        # boxes may overlap (parts a few cm apart): no merging, which grew one box over them all
        boxes.append((lo, hi, size))
    boxes.sort(key=lambda b: -b[2])
    return [(b[0], b[1]) for b in boxes[:cfg.max_local_fields]]


def train_local_field(dataset: Dataset, box_min, box_max, config: FieldConfig, poses: np.ndarray | None = None,
                      init_from: FieldModel | None = None, budget_s: float = 20.0, max_steps: int | None = None,
                      frames: list[int] | None = None, images: dict | None = None,
                      progress: ProgressFn | None = None, phase: str = "local", t0: float = 0.0,
                      should_stop: Callable[[], bool] | None = None,
                      appearance: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[FieldModel, dict[str, Any]]:
    """A fine field (``config.local_voxel``) in ``[box_min, box_max]`` trained only on the
    full-resolution rays that end on the table inside the box, with the (refined) ``poses``
    fixed. ``init_from``: a coarser model to start from (resampled), so the local field starts
    where the global one ended. The box's bottom must be the table plane."""
    cfg = config
    dev = init_from.device if init_from is not None else resolve_device(cfg.device)
    lo = np.asarray(box_min, float)
    hi = np.asarray(box_max, float)
    poses = dataset.poses() if poses is None else np.asarray(poses)
    frames = list(range(len(dataset))) if frames is None else frames
    t_start = time.perf_counter()
    rays = box_rays(dataset, frames, poses, lo, hi, 1, dev, images=images)
    v1 = cfg.local_voxel
    model = FieldModel(lo, hi, 2 * v1, cfg.colour_voxel_ratio, cfg.colour_features, cfg.table_texel,
                       cfg.density_scale, cfg.step_ratio, device=dev, density_init=cfg.density_init)
    if init_from is not None:
        _init_from(model, init_from)
    all_rays = len(rays)
    if init_from is not None and cfg.local_other_rays < 1.0:
        rays = _focus_rays(rays, model, poses, cfg.local_other_rays, cfg.seed + 2)
    corr = PoseCorrections(poses, device=dev)
    if appearance is not None:  # the images' exposures as the global field learned them
        corr.gain.data.copy_(appearance[0].to(dev))
        corr.bias.data.copy_(appearance[1].to(dev))
    lcfg = _local_cfg(cfg)
    tr = _Trainer(model, rays, corr, lcfg, (2 * v1, v1), (0.0, 0.3), False, cfg.seed + 1, dev)
    if init_from is not None:
        tr.occupied = model.update_occupancy(cfg.occupancy_threshold)
        tr.pruned = True
    steps = max_steps or cfg.max_steps
    samples = 0.0
    if progress is not None:  # the local field starts (its steps report every 10)
        progress(FieldProgress(phase, 0, steps, float("nan"), None, t0 + time.perf_counter() - t_start,
                               tr.samples_per_ray, tr.occupied))
    while True:
        el = time.perf_counter() - t_start
        frac = tr.step / steps  # the schedule follows the steps; the cap only ends training
        if frac >= 1.0 or el >= budget_s or (should_stop is not None and should_stop()):
            break
        tr.set_level(frac)
        loss = tr.train_step(frac)
        samples += tr.samples_per_ray * min(cfg.batch_rays, len(rays))
        if progress is not None and tr.step % 10 == 0:
            progress(FieldProgress(phase, tr.step, steps, loss, None, t0 + el, tr.samples_per_ray, tr.occupied))
    el = time.perf_counter() - t_start
    model.update_occupancy(cfg.occupancy_threshold, dilate=False)
    rep = {"box_min": lo.tolist(), "box_max": hi.tolist(), "voxel_m": model.voxel, "rays": len(rays),
           "stopped_by": "max_steps" if tr.step >= steps else ("stopped" if should_stop is not None and should_stop()
                                                               else "time_cap"),
           "rays_in_box": all_rays,
           "steps": tr.step, "seconds": round(el, 2), "train_psnr": _psnr(float(np.mean(tr.losses[-50:])))
           if tr.losses else None, "rays_per_s": round(tr.step * min(cfg.batch_rays, len(rays)) / max(el, 1e-9), 1),
           "samples_per_s": round(samples / max(el, 1e-9), 1)}
    return model, rep


@torch.no_grad()
def _focus_rays(rays: RayTable, model: FieldModel, poses: np.ndarray, other_fraction: float, seed: int,
                grow: float = 0.0015) -> RayTable:
    """The rays that cross the object (the box of the warm-started model's solid vertices, grown
    by ``grow``), and a random ``other_fraction`` of the rest (table and free space around it).

    Of the ~0.3–1 M rays that end in a local box most see only the table: the object's own
    rays are what the local field is for, so its steps are spent on them.
    """
    idx = _solid_vertices(model).nonzero()
    if idx.numel() == 0:
        return rays
    vox = model.density.voxel
    lo = idx.min(0).values.to(torch.float32) * vox + model.box_min - grow
    hi = idx.max(0).values.to(torch.float32) * vox + model.box_min + grow
    P = torch.as_tensor(np.asarray(poses), dtype=torch.float32, device=rays.dirs_cam.device)
    R, o = P[rays.frame, :3, :3], P[rays.frame, :3, 3]
    d = torch.einsum("nij,nj->ni", R, rays.dirs_cam.to(torch.float32))
    inv = 1.0 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
    t0 = (lo - o) * inv
    t1 = (hi - o) * inv
    near = torch.minimum(t0, t1).amax(1)
    far = torch.maximum(t0, t1).amin(1)
    hits = far >= near.clamp_min(0)
    g = torch.Generator(device="cpu").manual_seed(seed)
    other = torch.rand(len(rays), generator=g).to(hits.device) < other_fraction
    keep = (hits | other).nonzero().flatten()
    if keep.numel() < 1024:
        return rays
    return RayTable(rays.frame[keep], rays.dirs_cam[keep], rays.rgb[keep], rays.pixel[keep],
                    None if rays.texture is None else rays.texture[keep])


def _local_cfg(cfg: FieldConfig) -> FieldConfig:
    from dataclasses import replace

    # a warm-started local field needs no warm-up before pruning; its surfaces are pulled sharp
    return replace(cfg, warmup_steps=min(cfg.warmup_steps, 16), lambda_distortion=cfg.local_lambda_distortion)


@torch.no_grad()
def _init_from(model: FieldModel, src: FieldModel) -> None:
    for dst_grid, src_grid in ((model.density, src.density), (model.colour, src.colour)):
        pts = dst_grid.vertex_points()
        for s in range(0, pts.shape[0], 1 << 18):
            dst_grid.data.data[s:s + (1 << 18)] = src_grid(pts[s:s + (1 << 18)])
    # the local table: the global table's logits in the finest level, the coarse levels zero
    fine = cast(Texture2D, model.table.levels[-1])  # a ModuleList of Texture2D
    X, Y = fine.shape
    step = (fine.xy_max - fine.xy_min) / (torch.tensor(fine.shape, device=model.device) - 1)
    gx = torch.arange(X, device=model.device) * step[0] + fine.xy_min[0]
    gy = torch.arange(Y, device=model.device) * step[1] + fine.xy_min[1]
    xy = torch.stack(torch.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 2)
    for lv in cast("list[Texture2D]", model.table.levels):
        lv.data.data.zero_()
    fine.data.data.copy_(src.table(xy))
    model.mlp.load_state_dict(src.mlp.state_dict())
