"""The one simulated world that the simulated arm and camera share.

The world holds the TRUTH: the arm's true kinematics (nominal DH plus fixed encoder offsets),
the true hand-eye (nominal plus a fixed error), the scene, and the arm's joint state. The cell
only ever sees what a real cell would: joint readings (with noise), the nominal kinematics and
the nominal hand-eye, so its camera poses are off by millimetres, as on a real cell.

Joint semantics: ``q`` is the joint state in the controller's coordinates (what it commands and
reports, before reading noise). The physical flange pose is ``true_kin.fk(q)``, which applies
the encoder offsets; the cell's belief is ``nominal_kin.fk(q_reading)``.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from fitngp.camera import Intrinsics
from fitngp.drivers.config import ArmConfig, CameraConfig
from fitngp.drivers.kinematics import Kinematics
from fitngp.geometry import from_xyz_quat, make_T
from fitngp.sim.config import SimConfig


def sim_intrinsics(width: int, height: int, hfov_deg: float = 60.0,
                   dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)) -> Intrinsics:
    """The simulated camera's TRUE intrinsics: square pixels, centred principal point (slightly off)."""
    fx = (width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
    fx = float(fx)
    return Intrinsics(fx, fx, (width - 1) / 2.0 + 0.7, (height - 1) / 2.0 - 0.4, width, height, tuple(dist))


@dataclass
class SimTruth:
    """The fixed errors of one simulated cell (drawn once from ``SimErrors.seed``).

    ``frame_errors``: per capture, how far the camera pose the cell believes (nominal FK of the
    joints · nominal hand-eye) is from the true one; filled by the simulated camera, and the same
    list object is what :meth:`as_dict` hands the truth writer, so truth.json reports it as the
    scan goes."""

    joint_offsets: np.ndarray
    tcp_T_cam_nominal: np.ndarray
    tcp_T_cam_true: np.ndarray
    dh_true: Any = None  # the arm's TRUE DH table when sim.arm_errors is on
    frame_errors: list = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        d = {"joint_offsets": self.joint_offsets.tolist(),
             "tcp_T_cam_nominal": self.tcp_T_cam_nominal.tolist(),
             "tcp_T_cam_true": self.tcp_T_cam_true.tolist()}
        if self.dh_true is not None:
            d["dh_true"] = {"d": list(self.dh_true.d), "a": list(self.dh_true.a), "alpha": list(self.dh_true.alpha)}
        d["frame_errors"] = self.frame_errors  # live: see the class doc
        return d


def perturbed_dh(sim: SimConfig, model: str):
    """The arm's TRUE DH table: the nominal one with link-length and twist errors (seeded)."""
    from fitngp.drivers.kinematics import DH, MODELS

    e = sim.arm_errors
    dh = MODELS[model]
    rng = np.random.default_rng([e.seed, 1])
    s = e.link_length_std_mm / 1000.0
    return DH(dh.name + "_true", tuple(np.asarray(dh.d) + rng.normal(0, s, 6)),
              tuple(np.asarray(dh.a) + rng.normal(0, s, 6)),
              tuple(np.asarray(dh.alpha) + rng.normal(0, np.radians(e.twist_std_deg), 6)), dh.offset)


def gravity_deflection(base_T_tcp: np.ndarray, sim: SimConfig) -> np.ndarray:
    """The flange's sag under gravity as a left-multiplied base-frame correction: it droops (−z) and
    tilts (about the horizontal axis normal to the reach) in proportion to its horizontal reach."""
    e = sim.arm_errors
    p = base_T_tcp[:3, 3]
    reach = float(np.hypot(p[0], p[1]))
    if reach < 1e-6:
        return np.eye(4)
    radial = np.array([p[0], p[1], 0.0]) / reach
    axis = np.cross(np.array([0.0, 0.0, 1.0]), radial)  # tilting the tool "down and out"
    R = Rotation.from_rotvec(axis * np.radians(e.gravity_tilt_deg_per_m) * reach).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p - R @ p + np.array([0.0, 0.0, -e.gravity_droop_mm_per_m / 1000.0 * reach])
    return T


def vibration_error(sim: SimConfig, capture: int) -> np.ndarray:
    """The random per-view part: residual vibration at a random phase and the timing jitter against
    the arm's creep, as a small base-frame displacement of the camera (applied at the flange)."""
    e = sim.arm_errors
    rng = np.random.default_rng([e.seed, 2, capture])
    d = rng.normal(0, e.vibration_mm / 1000.0, 3) * np.sqrt(2) * np.cos(rng.uniform(0, 2 * np.pi))
    d += rng.normal(0, 1, 3) / np.sqrt(3) * e.residual_speed_mm_s / 1000.0 * rng.normal(0, e.timing_jitter_ms / 1000)
    w = rng.normal(0, np.radians(e.vibration_deg), 3) * np.sqrt(2) * np.cos(rng.uniform(0, 2 * np.pi))
    return make_T(Rotation.from_rotvec(w).as_matrix(), d)


def pose_error(believed: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """Translation (mm) and rotation (deg) from the believed camera pose to the true one."""
    dT = np.linalg.inv(believed) @ true
    ang = np.degrees(np.arccos(np.clip((np.trace(dT[:3, :3]) - 1) / 2, -1, 1)))
    return {"translation_mm": round(float(np.linalg.norm(true[:3, 3] - believed[:3, 3]) * 1000), 4),
            "rotation_deg": round(float(ang), 4)}


def draw_truth(sim: SimConfig, camera: CameraConfig) -> SimTruth:
    """Draw the cell's fixed errors: encoder offsets and a hand-eye error of the configured size."""
    rng = np.random.default_rng(sim.errors.seed)
    offsets = rng.normal(0.0, sim.errors.joint_offset_std_rad, 6)
    nominal = from_xyz_quat(camera.tcp_T_cam)
    d = rng.normal(size=3)
    d *= (sim.errors.hand_eye_translation_mm / 1000.0) / max(float(np.linalg.norm(d)), 1e-12)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    dR = Rotation.from_rotvec(axis * np.radians(sim.errors.hand_eye_rotation_deg)).as_matrix()
    true = nominal @ make_T(dR, d)
    return SimTruth(offsets, nominal, true)


@dataclass
class SimWorld:
    """Shared state of the simulated cell. Thread-safe through ``lock`` (the UI stops from another thread)."""

    sim: SimConfig
    arm: ArmConfig
    camera: CameraConfig
    scene: Any = None  # fitngp.sim.scene.Scene
    truth: SimTruth = field(init=False)
    view_index: int | None = None
    """The scan view being visited (announced by the scan before each move, :meth:`begin_view`);
    None outside a scan. Faults, capture noise, reading noise and vibration are keyed by it, so a
    resumed scan renders each view exactly as an uninterrupted one does."""
    q: np.ndarray = field(init=False)
    time: float = 0.0  # simulated time, s
    lock: threading.RLock = field(default_factory=threading.RLock, init=False)
    fired: set = field(default_factory=set, init=False)
    """The injected field and fit faults that have fired (each fires once per simulated cell)."""
    rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        self.truth = draw_truth(self.sim, self.camera)
        self.q = np.array(self.arm.home, dtype=float)
        self.rng = np.random.default_rng(self.sim.seed)
        self.true_kin = Kinematics(self.arm.model, joint_offsets=self.truth.joint_offsets)
        if self.sim.arm_errors.enabled:
            self.truth.dh_true = perturbed_dh(self.sim, self.arm.model)
        self.nominal_kin = Kinematics(self.arm.model)
        self.intrinsics = sim_intrinsics(self.camera.width, self.camera.height,
                                         dist=tuple(self.sim.render.distortion))

    def true_base_T_tcp(self, q: np.ndarray | None = None, capture: int | None = None) -> np.ndarray:
        """The physical flange: true FK (encoder offsets; with ``sim.arm_errors`` on, the true DH
        table and gravity deflection, and at a capture the vibration of that capture)."""
        q = self.q if q is None else q
        if not self.sim.arm_errors.enabled:
            return self.true_kin.fk(q)
        from fitngp.drivers.kinematics import dh_fk

        # pinocchio's model is built from the nominal DH table (tests/test_kinematics.py): the true
        # one differs by the parameter errors only
        T = dh_fk(np.asarray(q, float) + self.truth.joint_offsets, self.truth.dh_true)
        T = gravity_deflection(T, self.sim) @ T
        if capture is not None:
            T = T @ vibration_error(self.sim, capture)
        return T

    def true_base_T_cam(self, q: np.ndarray | None = None, capture: int | None = None) -> np.ndarray:
        """Where the camera really is: true FK · true hand-eye (at capture ``capture``: with its vibration)."""
        return self.true_base_T_tcp(q, capture) @ self.truth.tcp_T_cam_true

    def believed_base_T_cam(self, q: np.ndarray | None = None) -> np.ndarray:
        """What the cell believes: nominal FK · nominal hand-eye (without the reading noise)."""
        return self.nominal_kin.fk(self.q if q is None else q) @ self.truth.tcp_T_cam_nominal

    def begin_view(self, view_index: int) -> None:
        """The scan moves to view ``view_index`` next: the view's noise streams start from its own
        seed (not from a per-process count, which a resumed process would start again at 0)."""
        with self.lock:
            self.view_index = int(view_index)
            self.rng = np.random.default_rng([self.sim.seed, 31, int(view_index)])

    def joint_reading(self) -> np.ndarray:
        """What the encoders report now (with reading noise)."""
        with self.lock:
            return self.q + self.rng.normal(0.0, self.sim.errors.joint_noise_std_rad, 6)
