"""Configs of the radiance field, the fit and the object catalogue."""

from __future__ import annotations

from dataclasses import dataclass

from fitngp.options import option


@dataclass(frozen=True)
class FieldConfig:
    """The radiance field."""

    device: str = option("auto", "torch device: auto (CUDA when present), cpu, cuda, cuda:N")
    budget_s: float = option(180.0, "wall-clock training budget, s", gt=0)
    max_steps: int = option(100000, "training step budget", ge=1)
    seed: int = option(0, "seed for determinism", ge=0)
    refine_poses: bool = option(True, "learn a per-frame SE(3) correction of the camera poses")
    threads: int = option(0, "torch CPU threads (0 = all cores)", ge=0)


@dataclass(frozen=True)
class FitConfig:
    """The Fit-NGP fit."""

    hypotheses: int = option(216, "rotation hypotheses per proposal and model", ge=1)
    iterations: int = option(200, "Adam iterations", ge=1)
    lr_rotation: float = option(2.5e-2, "Adam learning rate on the rotation tangent", gt=0)
    lr_translation: float = option(1e-3, "Adam learning rate on the translation, m", gt=0)
    surface_points: int = option(1280, "surface samples per model", ge=16)
    beta: float = option(0.01, "occupancy s = 1 - exp(-exp(sigma) * beta) (paper)", gt=0)
    delta_s: float = option(0.0, "half-width of the surface band, m (0 = on the surface)", ge=0)
    delta_n: float = option(0.005, "offset of the normal band beyond the surface band, m", gt=0)
    use_normal_samples: bool = option(True, "ablation switch: samples along the normal")


@dataclass(frozen=True)
class ObjectsConfig:
    """Which objects to look for."""

    catalogue: str = option("config/objects/m8.yaml", "object catalogue YAML (name, mesh, units, symmetry, count)")
