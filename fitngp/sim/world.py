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
    """The fixed errors of one simulated cell (drawn once from ``SimErrors.seed``)."""

    joint_offsets: np.ndarray
    tcp_T_cam_nominal: np.ndarray
    tcp_T_cam_true: np.ndarray

    def as_dict(self) -> dict[str, Any]:
        return {"joint_offsets": self.joint_offsets.tolist(),
                "tcp_T_cam_nominal": self.tcp_T_cam_nominal.tolist(),
                "tcp_T_cam_true": self.tcp_T_cam_true.tolist()}


def draw_truth(sim: SimConfig, camera: CameraConfig) -> SimTruth:
    """Draw the cell's fixed errors: encoder offsets and a hand-eye error of the configured size."""
    rng = np.random.default_rng(sim.errors.seed)
    offsets = rng.normal(0.0, sim.errors.joint_offset_std_rad, 6)
    nominal = from_xyz_quat(camera.tcp_T_cam)
    d = rng.normal(size=3)
    d *= (sim.errors.hand_eye_translation_mm / 1000.0) / max(np.linalg.norm(d), 1e-12)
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
    q: np.ndarray = field(init=False)
    time: float = 0.0  # simulated time, s
    lock: threading.RLock = field(default_factory=threading.RLock, init=False)
    rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        self.truth = draw_truth(self.sim, self.camera)
        self.q = np.array(self.arm.home, dtype=float)
        self.rng = np.random.default_rng(self.sim.seed)
        self.true_kin = Kinematics(self.arm.model, joint_offsets=self.truth.joint_offsets)
        self.nominal_kin = Kinematics(self.arm.model)
        self.intrinsics = sim_intrinsics(self.camera.width, self.camera.height,
                                         dist=tuple(self.sim.render.distortion))

    def true_base_T_tcp(self, q: np.ndarray | None = None) -> np.ndarray:
        return self.true_kin.fk(self.q if q is None else q)

    def true_base_T_cam(self, q: np.ndarray | None = None) -> np.ndarray:
        """Where the camera really is: true FK · true hand-eye."""
        return self.true_base_T_tcp(q) @ self.truth.tcp_T_cam_true

    def joint_reading(self) -> np.ndarray:
        """What the encoders report now (with reading noise)."""
        with self.lock:
            return self.q + self.rng.normal(0.0, self.sim.errors.joint_noise_std_rad, 6)
