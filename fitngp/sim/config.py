"""The simulated cell's config: scene, rendering, the true-vs-nominal errors and injected faults."""

from __future__ import annotations

from dataclasses import dataclass, field

from fitngp.options import option


@dataclass(frozen=True)
class SimErrors:
    """How the simulated cell's truth differs from what the cell believes (like a real cell)."""

    joint_offset_std_rad: float = option(
        0.0005, "std of fixed per-joint encoder offsets of the TRUE arm", ge=0, le=0.05)
    joint_noise_std_rad: float = option(0.00002, "std of per-reading encoder noise", ge=0, le=0.01)
    hand_eye_translation_mm: float = option(2.0, "size of the TRUE hand-eye's translation error, mm", ge=0, le=50)
    hand_eye_rotation_deg: float = option(0.5, "size of the TRUE hand-eye's rotation error, deg", ge=0, le=10)
    seed: int = option(7, "seed of the errors (fixed per simulated cell)", ge=0)


@dataclass(frozen=True)
class SimFaults:
    """Faults to rehearse: each triggers once at the given scan view index (-1 = never)."""

    protective_stop_at_view: int = option(-1, "protective stop while moving to this view", ge=-1)
    disconnect_at_view: int = option(-1, "connection lost while moving to this view", ge=-1)
    stall_at_view: int = option(-1, "receive data stops updating (stale) at this view", ge=-1)
    camera_timeout_at_view: int = option(-1, "capture times out at this view", ge=-1)


@dataclass(frozen=True)
class RenderConfig:
    """The ray-cast renderer."""

    supersample: int = option(3, "rays per pixel side (3 → 3×3 anti-aliasing)", ge=1, le=8)
    noise_std: float = option(0.01, "sensor noise std on [0,1] intensities", ge=0, le=0.2)
    shadows: bool = option(True, "cast shadow rays toward the key light")
    specular: float = option(0.6, "specular strength of metal parts", ge=0, le=5)
    distortion: tuple[float, float, float, float, float] = option(
        (0.0, 0.0, 0.0, 0.0, 0.0), "TRUE lens distortion k1 k2 p1 p2 k3 (OpenCV)")


@dataclass(frozen=True)
class SimConfig:
    """The simulated cell."""

    scene: str = option("default", "scene name (see `fitngp sim scenes`) or a scene YAML file")
    seed: int = option(0, "seed for capture noise", ge=0)
    step_time_s: float = option(0.002, "simulated control period of the arm, s", gt=0, le=0.1)
    realtime: bool = option(False, "sleep so simulated motion takes real time (UI demos)")
    errors: SimErrors = field(default_factory=SimErrors, metadata={"doc": "true-vs-nominal errors"})
    faults: SimFaults = field(default_factory=SimFaults, metadata={"doc": "injected faults"})
    render: RenderConfig = field(default_factory=RenderConfig, metadata={"doc": "renderer"})
