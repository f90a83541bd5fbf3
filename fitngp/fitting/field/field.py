"""A trained field: density queries, renders, bakes, mesh export, save / load.

:class:`Field` satisfies :class:`fitngp.fitting.density.DensityField`. It holds a global model
over the workspace and optionally fine local models in boxes around the objects; inside a
local box the local model answers (composite).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fitngp.camera import Intrinsics
from fitngp.errors import InputError
from fitngp.fitting.field.data import camera_dirs
from fitngp.fitting.field.model import FieldModel, RayBundle
from fitngp.io import atomic_write_bytes, atomic_write_json

CHECKPOINT = "field.pt"

_MODEL_ARGS = ("colour_voxel_ratio", "colour_features", "table_texel", "density_scale", "step_ratio")


def model_spec(m: FieldModel) -> dict[str, Any]:
    return {"box_min": m.box_min.tolist(), "box_max": m.box_max.tolist(), "voxel": m.voxel,
            **{k: getattr(m, k) for k in _MODEL_ARGS}}


def model_from_spec(spec: dict[str, Any], state: dict | None, device: torch.device) -> FieldModel:
    m = FieldModel(spec["box_min"], spec["box_max"], spec["voxel"], device=device,
                   **{k: spec[k] for k in _MODEL_ARGS})
    if state is not None:
        m.load_grid_state(state)
    return m


@dataclass
class BakedDensity:
    """σ (1/m) sampled at the vertices of a regular grid: ``sigma[i, j, k]`` at
    ``origin + (i, j, k) · voxel``."""

    sigma: np.ndarray
    origin: np.ndarray
    voxel: float

    def opacity(self, length: float) -> np.ndarray:
        """Opacity ``1 − exp(−σ·length)`` of a segment of ``length`` m at each vertex."""
        return 1.0 - np.exp(-self.sigma * float(length))


def _check_points(points: torch.Tensor) -> torch.Tensor:
    if not isinstance(points, torch.Tensor):
        points = torch.as_tensor(np.asarray(points), dtype=torch.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"density: points must be (N, 3) metres, got shape {tuple(points.shape)}")
    return points


class Field:
    """A trained radiance field over the workspace (base frame, metres)."""

    def __init__(self, model: FieldModel, locals_: list[FieldModel] | None = None,
                 meta: dict[str, Any] | None = None, refined_poses: np.ndarray | None = None):
        self.model = model
        self.local_models = list(locals_ or [])
        self.meta = dict(meta or {})
        self.refined_poses = refined_poses

    @property
    def device(self) -> torch.device:
        return self.model.device

    @property
    def box(self) -> tuple[np.ndarray, np.ndarray]:
        return self.model.box_min.cpu().numpy(), self.model.box_max.cpu().numpy()

    @property
    def table_z(self) -> float:
        return self.model.table_z

    # ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def density(self, points: torch.Tensor, batch: int = 1 << 18) -> torch.Tensor:
        """(N, 3) float32 metres (base) → (N,) float32 σ ≥ 0 in 1/m. Zero outside the field's box
        and below the table (the table itself is a plane, not density)."""
        points = _check_points(points)
        in_dev = points.device
        out = torch.zeros(points.shape[0], dtype=torch.float32, device=self.device)
        for s in range(0, points.shape[0], batch):
            p = points[s:s + batch].to(self.device, torch.float32)
            out[s:s + batch] = self._density(p)
        return out.to(in_dev)

    def _density(self, p: torch.Tensor) -> torch.Tensor:
        m = self.model
        inside = ((p >= m.box_min) & (p <= m.box_max)).all(1)
        sig = torch.zeros(p.shape[0], device=p.device)
        if bool(inside.any()):
            sig[inside] = m.sigma(p[inside])
        for lm in self.local_models:
            ins = ((p >= lm.box_min) & (p <= lm.box_max)).all(1)
            if bool(ins.any()):
                sig[ins] = lm.sigma(p[ins])
        return sig

    # ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def render_rays(self, origins: torch.Tensor, dirs: torch.Tensor, chunk: int = 1 << 13) -> dict[str, torch.Tensor]:
        """Render rays (base frame). Rays that end on the table inside a local box are rendered
        by that local model. Returns ``rgb`` (B,3), ``t``/``t_median`` (m along the ray),
        ``opacity``, ``valid`` (the ray ends inside the field's box)."""
        outs: dict[str, list[torch.Tensor]] = {}
        for s in range(0, origins.shape[0], chunk):
            o = origins[s:s + chunk].to(self.device)
            d = dirs[s:s + chunk].to(self.device)
            r = self.model.render(RayBundle(o, d))
            res = {"rgb": r["rgb"], "t": r["t"], "t_median": r["t_median"], "opacity": r["opacity"],
                   "valid": r["on_table"]}
            for lm in self.local_models:
                _, _, _, on_t = lm.ray_limits(o, d)
                if bool(on_t.any()):
                    idx = on_t.nonzero(as_tuple=True)[0]
                    rl = lm.render(RayBundle(o[idx], d[idx]))
                    for k in ("rgb", "t", "t_median", "opacity"):
                        res[k][idx] = rl[k]
            for k, v in res.items():
                outs.setdefault(k, []).append(v)
        return {k: torch.cat(v) for k, v in outs.items()}

    @torch.no_grad()
    def render(self, base_T_cam: np.ndarray, intrinsics: Intrinsics, chunk: int = 1 << 13) -> dict[str, np.ndarray]:
        """Render one camera (``base_T_cam`` OpenCV axes, 4×4). Returns ``rgb`` (H, W, 3) float
        in [0, 1], ``depth`` (H, W) z-depth along the optical axis in m from the median of the
        weights (inf where the ray does not end inside the field's box), ``depth_mean``,
        ``opacity`` (H, W) of the objects (the table excluded)."""
        T = np.asarray(base_T_cam, float)
        if T.shape != (4, 4):
            raise InputError(f"render: base_T_cam must be 4×4, got {T.shape}")
        dc = torch.from_numpy(camera_dirs(intrinsics)).to(self.device)
        R = torch.as_tensor(T[:3, :3], dtype=torch.float32, device=self.device)
        o = torch.as_tensor(T[:3, 3], dtype=torch.float32, device=self.device).expand(dc.shape[0], 3)
        d = dc @ R.T
        r = self.render_rays(o, d, chunk)
        H, W = intrinsics.height, intrinsics.width
        zf = dc[:, 2]
        valid = r["valid"]
        inf = torch.full_like(zf, float("inf"))
        return {"rgb": r["rgb"].clamp(0, 1).view(H, W, 3).cpu().numpy(),
                "depth": torch.where(valid, r["t_median"] * zf, inf).view(H, W).cpu().numpy(),
                "depth_mean": torch.where(valid, r["t"] * zf, inf).view(H, W).cpu().numpy(),
                "opacity": r["opacity"].view(H, W).cpu().numpy()}

    # ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def bake(self, box_min, box_max, voxel: float) -> BakedDensity:
        """σ on a regular grid over ``[box_min, box_max]`` (m) with spacing ``voxel``."""
        lo = np.asarray(box_min, float)
        hi = np.asarray(box_max, float)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(hi <= lo) or voxel <= 0:
            raise InputError("bake: need box_min < box_max (3 numbers each, m) and voxel > 0")
        n = np.floor((hi - lo) / voxel + 1e-6).astype(int) + 1
        if int(np.prod(n)) > 400_000_000:
            raise InputError(f"bake: {n.tolist()} vertices is too many; use a larger voxel or a smaller box")
        axes = [torch.arange(int(n[a]), dtype=torch.float32, device=self.device) * voxel + float(lo[a])
                for a in range(3)]
        sig = np.empty(tuple(n), np.float32)
        gy, gz = torch.meshgrid(axes[1], axes[2], indexing="ij")
        yz = torch.stack([gy.reshape(-1), gz.reshape(-1)], 1)
        for i in range(int(n[0])):
            p = torch.cat([torch.full((yz.shape[0], 1), float(axes[0][i]), device=self.device), yz], 1)
            sig[i] = self._density(p).view(int(n[1]), int(n[2])).cpu().numpy()
        return BakedDensity(sig, lo.astype(np.float64), float(voxel))

    def mesh_level(self, voxel: float) -> float:
        """σ at which a ray step of ``voxel`` is half opaque: the surface of the mesh export."""
        return float(np.log(2.0) / voxel)

    def export_mesh(self, path: str | Path, voxel: float = 0.0005, box_min=None, box_max=None,
                    level: float | None = None) -> dict[str, Any]:
        """Marching-cubes mesh (PLY, metres, base frame) of the density at ``level`` (default:
        half-opaque per voxel). Returns vertex and face counts."""
        from skimage import measure

        lo, hi = self.box
        lo = np.asarray(box_min if box_min is not None else lo, float)
        hi = np.asarray(box_max if box_max is not None else hi, float)
        baked = self.bake(lo, hi, voxel)
        lvl = self.mesh_level(voxel) if level is None else float(level)
        vol = np.pad(baked.sigma, 1, constant_values=0.0)
        if not (vol.max() > lvl > vol.min()):
            raise InputError(f"export-mesh: no surface at σ = {lvl:.1f} 1/m in the box (max σ {vol.max():.1f})")
        verts, faces, _, _ = measure.marching_cubes(vol, level=lvl, spacing=(voxel, voxel, voxel))
        verts = verts - voxel + baked.origin
        write_ply(path, verts, faces)
        return {"vertices": int(len(verts)), "faces": int(len(faces)), "level": lvl}

    # ------------------------------------------------------------------------------------------
    def save(self, out_dir: str | Path, extra: dict[str, Any] | None = None) -> Path:
        """Write ``out_dir/field.pt`` (atomically) and ``out_dir/field.json`` (readable summary)."""
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        doc = {"model": {"spec": model_spec(self.model), "state": _cpu(self.model.grid_state())},
               "locals": [{"spec": model_spec(m), "state": _cpu(m.grid_state())} for m in self.local_models],
               "meta": self.meta, "refined_poses": self.refined_poses, **(extra or {})}
        import io

        buf = io.BytesIO()
        torch.save(doc, buf)
        atomic_write_bytes(out_dir / CHECKPOINT, buf.getvalue())
        atomic_write_json(out_dir / "field.json", {
            "format": "fitngp-field-1", "box_min": self.model.box_min.tolist(), "box_max": self.model.box_max.tolist(),
            "voxel_m": self.model.voxel, "table_z": self.table_z,
            "local_fields": [{"box_min": m.box_min.tolist(), "box_max": m.box_max.tolist(), "voxel_m": m.voxel}
                             for m in self.local_models], "meta": self.meta})
        return out_dir / CHECKPOINT


def _cpu(st: dict) -> dict:
    return {"voxel": st["voxel"], "state": {k: v.cpu() for k, v in st["state"].items()}}


def resolve_device(name: str = "auto") -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"field.device: {name} requested but CUDA is not available (use auto or cpu)")
    return dev


def read_checkpoint(path: Path) -> dict[str, Any]:
    if path.is_dir():
        path = path / CHECKPOINT
    if not path.is_file():
        raise InputError(f"{path}: no field checkpoint here (train one with `fitngp field train`)")
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # truncated or foreign file
        raise InputError(f"{path}: not a readable field checkpoint ({e})") from None


def load_field(path: str | Path, device: str = "auto") -> Field:
    """Load a field saved by :func:`train_field` (a folder with ``field.pt``, or the file)."""
    doc = read_checkpoint(Path(path))
    dev = resolve_device(device)
    try:
        model = model_from_spec(doc["model"]["spec"], doc["model"]["state"], dev)
        locals_ = [model_from_spec(d["spec"], d["state"], dev) for d in doc.get("locals", [])]
    except (KeyError, RuntimeError) as e:
        raise InputError(f"{path}: field checkpoint is incomplete or from another version ({e})") from None
    return Field(model, locals_, doc.get("meta", {}), doc.get("refined_poses"))


def write_ply(path: str | Path, verts: np.ndarray, faces: np.ndarray) -> None:
    """Binary little-endian PLY of a triangle mesh."""
    verts = np.asarray(verts, "<f4")
    faces = np.asarray(faces, "<i4")
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(verts)}\nproperty float x\nproperty float y\nproperty float z\n"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n").encode()
    fbuf = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    fbuf["n"] = 3
    fbuf["i"] = faces
    atomic_write_bytes(path, header + verts.tobytes() + fbuf.tobytes())
