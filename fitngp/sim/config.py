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
class ArmPoseErrors:
    """A real arm's pose error beyond encoder offsets (off by default: the default cell and the M8
    protocol keep their numbers; ``config/realistic/cell.yaml`` turns it on). COMMON to every view
    of a scan: kinematic parameter errors (DH link lengths / offsets, twists) and gravity
    deflection (the flange droops and tilts with its horizontal reach); RANDOM per view: residual
    vibration at the capture (a decaying oscillation after the move, sampled at a random phase:
    the capture's timing against the ringing) and a timing jitter along the last move."""

    enabled: bool = option(False, "apply the arm's pose error to the TRUE camera poses")
    link_length_std_mm: float = option(0.12, "std of the DH d and a errors, mm", ge=0, le=10)
    twist_std_deg: float = option(0.05, "std of the DH twist (alpha) errors, deg", ge=0, le=2)
    gravity_droop_mm_per_m: float = option(0.6, "flange droop per metre of horizontal reach, mm", ge=0, le=20)
    gravity_tilt_deg_per_m: float = option(0.2, "flange tilt per metre of horizontal reach, deg", ge=0, le=5)
    vibration_mm: float = option(0.35, "residual vibration amplitude at the capture, mm (1 sigma)", ge=0, le=20)
    vibration_deg: float = option(0.18, "residual vibration's rotation amplitude at the capture, deg", ge=0, le=5)
    timing_jitter_ms: float = option(2.0, "std of the capture's timing against the arm's state, ms", ge=0, le=100)
    residual_speed_mm_s: float = option(1.0, "the arm's creep speed at the capture, mm/s", ge=0, le=100)
    seed: int = option(11, "seed of the common errors (per-view ones use the capture count too)", ge=0)


@dataclass(frozen=True)
class SimFaults:
    """Faults to rehearse, each once (-1 = never): the arm's and the camera's at a scan view index
    (the view's ``view_index`` in transforms.json, not the count of moves), the field's at a
    global training step, the fit's at a fraction of its work."""

    protective_stop_at_view: int = option(-1, "protective stop while moving to this view", ge=-1)
    disconnect_at_view: int = option(-1, "connection lost while moving to this view", ge=-1)
    stall_at_view: int = option(-1, "receive data stops updating (stale) at this view", ge=-1)
    camera_timeout_at_view: int = option(-1, "capture times out at this view", ge=-1)
    checkpoint_error_at_step: int = option(-1, "the field's first checkpoint write at or after this training "
                                               "step fails (a full disk)", ge=-1)
    device_lost_at_step: int = option(-1, "the compute device is lost at this field training step "
                                          "(reported at the next progress, every 10 steps)", ge=-1)
    fit_device_lost_at: float = option(-1.0, "the compute device is lost when the fit has done this fraction of "
                                             "its work (0 = at its start, 1 = before poses.json)", ge=-1, le=1)


@dataclass(frozen=True)
class RenderConfig:
    """The ray-cast renderer."""

    supersample: int = option(3, "rays per pixel side (3 → 3×3 anti-aliasing)", ge=1, le=8)
    noise_std: float = option(0.01, "sensor noise std on [0,1] intensities", ge=0, le=0.2)
    shadows: bool = option(True, "cast shadow rays toward the key light")
    specular: float = option(0.6, "specular strength of metal parts", ge=0, le=5)
    distortion: tuple[float, float, float, float, float] = option(
        (0.0, 0.0, 0.0, 0.0, 0.0), "TRUE lens distortion k1 k2 p1 p2 k3 (OpenCV)")
    threads: int = option(0, "raycast: threads for the table's and patches' per-ray work (0 = all cores; the "
                             "image is the same for any count)", ge=0, le=256)
    engine: str = option("raycast", "raycast (fast, the tests') or pbr (Mitsuba path tracer: pip install "
                         "-e '.[pbr]')", choices=("raycast", "pbr"))
    pbr_spp: int = option(16, "pbr: samples per pixel", ge=1, le=4096)
    pbr_denoise: bool = option(True, "pbr: remove the path tracer's Monte Carlo noise (Intel Open Image Denoise) "
                                     "before the sensor model adds a camera's own noise")
    pbr_max_depth: int = option(3, "pbr: path length (3: direct light and one indirect bounce)", ge=2, le=64)
    pbr_mat_filter_mm: float = option(0.6, "pbr: the mat print's pre-filter (≈ a pixel's footprint), mm", ge=0, le=10)
    pbr_threads: int = option(0, "pbr: render threads (0 = all cores)", ge=0, le=256)
    pbr_exposure: float = option(0.5, "pbr: linear radiance → sensor value", gt=0, le=100)
    pbr_light_gain: float = option(1.0, "pbr: scale of the scene lights' radiance", ge=0, le=100)
    pbr_env_gain: float = option(0.6, "pbr: scale of the room environment's radiance", ge=0, le=100)
    pbr_exposure_ev: float = option(0.12, "pbr: std of the per-image exposure, stops", ge=0, le=2)
    pbr_wb: float = option(0.02, "pbr: std of the per-image white-balance gains", ge=0, le=0.5)
    pbr_shot: float = option(0.0004, "pbr: shot-noise variance per unit signal on [0,1]", ge=0, le=0.1)
    pbr_read: float = option(0.006, "pbr: read-noise std on [0,1]", ge=0, le=0.2)


@dataclass(frozen=True)
class SimConfig:
    """The simulated cell."""

    scene: str = option("default", "scene name (see `fitngp sim scenes`) or a scene YAML file")
    seed: int = option(0, "seed for capture noise", ge=0)
    step_time_s: float = option(0.002, "simulated control period of the arm, s", gt=0, le=0.1)
    realtime: bool = option(False, "sleep so simulated motion takes real time (UI demos)")
    render_cache: str = option("", "a folder where the simulated camera keeps each image it renders and reads it "
                                   "back when the same view is asked again (same scene, renderer, true pose and "
                                   "noise seed): a replayed scan then costs the CPU what a real camera's frames "
                                   "do; '' = off (a relative path is under the current folder)")
    errors: SimErrors = field(default_factory=SimErrors, metadata={"doc": "true-vs-nominal errors"})
    arm_errors: ArmPoseErrors = field(default_factory=ArmPoseErrors,
                                      metadata={"doc": "a real arm's pose error (kinematics, gravity, vibration)"})
    faults: SimFaults = field(default_factory=SimFaults, metadata={"doc": "injected faults"})
    render: RenderConfig = field(default_factory=RenderConfig, metadata={"doc": "renderer"})
