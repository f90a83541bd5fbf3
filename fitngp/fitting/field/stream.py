"""Training while the scan runs: the views as they land, and how the trainer takes them in.

On a real arm the scan takes about a minute (78 views at the UR5e's 1.5 rad/s: 57 s of arm
time). A field that waits for the last view spends that minute idle. With an intake
(:class:`ViewIntake`) :func:`~fitngp.fitting.field.train.train_field` starts on the first
``stream_min_views`` views and, every ``stream_poll_steps`` steps, takes in the views that
landed since: their rays join the trainer's ray table, held-out views join the PSNR check, and
each new frame's pose starts from its nominal pose times the correction shared by all frames
(and, where per-frame refinement is on, is aligned to the field as it stands before its rays
train it: :func:`align_new_frames`).

Pacing: while the scan runs, the trainer may not pass ``stream_lead`` × ``max_steps`` ×
(views landed / views expected) steps; it waits for the next view there. So every view is
trained for at least the last ``1 − stream_lead`` of the global steps, however fast the
device, and the schedules (resolution, pose windows, alignment rounds) still follow the step
count alone. A streamed field is not bit-identical to one trained after the scan (the order in
which rays are drawn differs); the non-streaming path is unchanged (same seed ⇒ same field).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from fitngp.dataset import Dataset
from fitngp.fitting.field.data import RayTable


@dataclass
class ViewIntake:
    """Where a streaming trainer gets its views.

    ``source()``: the dataset as it stands on disk now, in its own order (the scan's writer keeps
    frames sorted by view index, so a view that lands may come before others); ``expected``: how
    many views the scan will deliver (its plan); ``finished()``: True once no more will land (the
    scan ended, complete or not). ``landed_at``: filled by the trainer, (step, views) each time it
    took new ones in.
    """

    source: Callable[[], Dataset]
    expected: int
    finished: Callable[[], bool]
    landed_at: list[tuple[int, int]] = field(default_factory=list)
    _order: list[str] = field(default_factory=list, repr=False)
    _last: Dataset | None = field(default=None, repr=False)

    def poll(self) -> Dataset:
        """The views landed so far, in the order they landed: a frame once there keeps its place
        (the trainer's pose slot and rays refer to it by position)."""
        raw = self.source()
        self._last = raw
        by_path = {f.file_path: f for f in raw.frames}
        seen = set(self._order)
        self._order += [f.file_path for f in raw.frames if f.file_path not in seen]
        return Dataset(raw.root, [by_path[k] for k in self._order if k in by_path], raw.meta)

    def canonical(self) -> tuple[Dataset, list[int]]:
        """(the dataset as on disk at the last look, for each of its frames the position it
        landed at in :meth:`poll`'s order)."""
        raw = self._last if self._last is not None else self.source()
        slot = {k: i for i, k in enumerate(self._order)}
        return raw, [slot[f.file_path] for f in raw.frames]

    def wait_for(self, n: int, should_stop: Callable[[], bool] | None = None, period_s: float = 0.05) -> Dataset:
        """The dataset once it has ``n`` views (or the scan finished, or a stop was asked)."""
        while True:
            ds = self.poll()
            if len(ds) >= n or self.finished() or (should_stop is not None and should_stop()):
                return ds
            time.sleep(period_s)


class ScanFeed:
    """A :class:`ViewIntake` source fed by the scan itself, thread-safe: the scan calls
    :meth:`landed` after each view is on disk and :meth:`close` when it ends; the trainer's
    ``poll`` reads the dataset folder again only when a view landed since its last read."""

    def __init__(self, load: Callable[[], Dataset], expected: int):
        self._load = load
        self._lock = threading.Lock()
        self._count = 0
        self._read = -1
        self._closed = False
        self._ds: Dataset | None = None
        self.expected = int(expected)

    def landed(self) -> None:
        with self._lock:
            self._count += 1

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._count += 1   # one more read: the final state of the folder

    def finished(self) -> bool:
        with self._lock:
            return self._closed

    def poll(self) -> Dataset:
        with self._lock:
            count = self._count
        if self._ds is None or count != self._read:
            self._ds = self._load()
            self._read = count
        return self._ds

    def intake(self) -> ViewIntake:
        return ViewIntake(self.poll, self.expected, self.finished)


def reorder_frames(poses, rays: RayTable, order: list[int]):
    """The trainer's frames put back in the dataset's own order: ``order[c]`` is the slot (the
    landing position) of the dataset's frame c. Returns (the corrections of those frames in that
    order, the rays with their frame indices renumbered, slot → frame index map). Slots never
    filled (a scan that delivered fewer views than planned) are dropped."""
    from fitngp.fitting.field.poses import PoseCorrections

    idx = torch.as_tensor(order, dtype=torch.int64, device=poses.nominal.device)
    out = PoseCorrections(poses.nominal[idx].cpu().numpy(), device=poses.nominal.device)
    with torch.no_grad():
        for k in ("rho", "phi", "gain", "bias"):
            getattr(out, k).copy_(getattr(poses, k)[idx])
        for k in ("rho_shared", "phi_shared"):
            getattr(out, k).copy_(getattr(poses, k))
    to_frame = torch.full((int(poses.nominal.shape[0]),), -1, dtype=torch.int64, device=rays.frame.device)
    to_frame[idx.to(rays.frame.device)] = torch.arange(len(order), device=rays.frame.device)
    moved = RayTable(to_frame[rays.frame], rays.dirs_cam, rays.rgb, rays.pixel, rays.texture)
    return out, moved, to_frame.cpu().tolist()


class SeenCells:
    """Where the streamed views have looked: for each cell of a coarse grid over the field's box,
    the global step at which it first fell inside a training view's frustum.

    The field starts transparent (``field.density_init``), so once the warm-up is over the
    occupancy update prunes every cell whose density is still the initial one. After the scan
    that is right: every cell a view sees has been trained. While the scan streams in it is not:
    a part that only the later views see would be pruned before its first ray lands, and a
    pruned cell gets no gradient, so it never grows back. :meth:`keep` gives the cells a view
    first saw fewer than ``grace`` steps ago: the trainer keeps those occupied for
    ``early_prune_step`` steps and prunes them leniently until ``warmup_steps`` (the schedule the
    whole box has after the scan; ``_Trainer.update_occupancy``). Cells no view has seen yet may
    be pruned (no training ray reaches them, and keeping them would raise the marching start to
    the box's top), and are occupied again when the first view that sees them lands: their
    density is still the initial one.
    """

    def __init__(self, box_min: torch.Tensor, box_max: torch.Tensor, cell_m: float = 0.004):
        lo = box_min.detach().float()
        ext = box_max.detach().float() - lo
        self.n = [max(1, int(np.ceil(float(e) / cell_m))) for e in ext]
        self.lo = lo
        self.size = ext / torch.tensor(self.n, dtype=torch.float32, device=lo.device)
        axes = [lo[a] + (torch.arange(n, device=lo.device, dtype=torch.float32) + 0.5) * self.size[a]
                for a, n in enumerate(self.n)]
        g = torch.meshgrid(*axes, indexing="ij")
        self.centres = torch.stack(g, -1).reshape(-1, 3)
        self.first = torch.full((len(self.centres),), np.iinfo(np.int64).max, dtype=torch.int64, device=lo.device)
        self._index: dict[tuple[int, ...], tuple[torch.Tensor, ...]] = {}

    def mark(self, intrinsics, base_T_cam: np.ndarray, step: int) -> None:
        """The cells inside one view's frustum (pinhole, no distortion: a cell is 4 mm) are seen at ``step``."""
        T = torch.as_tensor(np.asarray(base_T_cam, float), dtype=torch.float32, device=self.centres.device)
        pc = (self.centres - T[:3, 3]) @ T[:3, :3]
        z = pc[:, 2]
        zs = z.clamp_min(1e-6)
        u = intrinsics.fx * pc[:, 0] / zs + intrinsics.cx
        v = intrinsics.fy * pc[:, 1] / zs + intrinsics.cy
        inside = (z > 0.01) & (u >= 0) & (u < intrinsics.width) & (v >= 0) & (v < intrinsics.height)
        self.first[inside] = self.first[inside].clamp_max(int(step))

    def keep(self, model, step: int, grace: int) -> torch.Tensor | None:
        """A bool mask over ``model``'s occupancy cells (its present resolution): the cells to keep
        occupied at ``step``; None where there are none."""
        coarse = (self.first <= int(step)) & (self.first > int(step) - int(grace))
        if not bool(coarse.any()):
            return None
        xs, ys, zs = model.cell_centres_axes()
        key = (len(xs), len(ys), len(zs))
        if key not in self._index:
            self._index[key] = tuple(((c - self.lo[a]) / self.size[a]).long().clamp(0, self.n[a] - 1)
                                     for a, c in enumerate((xs, ys, zs)))
        ix, iy, iz = self._index[key]
        c3 = coarse.reshape(self.n)
        return c3[ix[:, None, None], iy[None, :, None], iz[None, None, :]]


def step_cap(max_steps: int, lead: float, landed: int, expected: int) -> int:
    """The last global step a streaming trainer may take with ``landed`` of ``expected`` views in."""
    return int(max_steps * lead * min(landed, expected) / max(expected, 1))


def concat_rays(a: RayTable, b: RayTable) -> RayTable:
    """The ray table ``a`` grown by ``b``'s rows."""
    tex = None if a.texture is None or b.texture is None else torch.cat([a.texture, b.texture])
    return RayTable(torch.cat([a.frame, b.frame]), torch.cat([a.dirs_cam, b.dirs_cam]), torch.cat([a.rgb, b.rgb]),
                    torch.cat([a.pixel, b.pixel]), tex)


def padded_poses(ds: Dataset, expected: int) -> np.ndarray:
    """(max(expected, len(ds)), 4, 4) nominal poses: the landed frames', identity for the rest."""
    n = max(expected, len(ds))
    P = np.tile(np.eye(4), (n, 1, 1))
    if len(ds):
        P[:len(ds)] = ds.poses()
    return P


def align_new_frames(tr, frames: list[int], iterations: int, rays_per_frame: int, lr_translation: float,
                     lr_rotation: float) -> dict:
    """Fit each new frame's own correction to the field as it stands (the field held still), on
    that frame's rays only: a late frame joins with the pose the field sees, not a pose error the
    field must absorb. Returns the photometric error of their rays before and after."""
    from fitngp.fitting.field.train import _get_poses, _set_poses, fit_frame_poses, frame_weights

    rays = tr.rays
    sel = torch.isin(rays.frame, torch.as_tensor(frames, device=rays.frame.device))
    w = frame_weights(rays.frame, rays.texture, int(tr.poses.nominal.shape[0])) * sel.float()
    if float(w.sum()) <= 0:
        return {"frames": frames, "before": None, "after": None}
    kept_state = _get_poses(tr.poses)
    before, after = fit_frame_poses(tr.model, tr.poses, rays.frame, rays.dirs_cam, rays.rgb.float() / 255.0, w,
                                    iterations, len(frames) * rays_per_frame, lr_translation, lr_rotation, tr.gen,
                                    shared=False, limits=(tr.cfg.max_pose_translation,
                                                          tr.cfg.max_pose_rotation_deg * np.pi / 180.0))
    kept = after < before
    if not kept:
        _set_poses(tr.poses, kept_state)
    return {"frames": frames, "before": before, "after": after, "kept": kept}
