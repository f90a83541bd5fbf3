"""The driver interfaces: ``Arm``, ``Camera``, ``Gripper``, their data types and typed faults.

Conventions (DESIGN.md): metres and radians; ``a_T_b`` is the 4×4 pose of frame b in frame a;
the world is the robot base; cameras are OpenCV-style (x right, y down, z forward).
Faults are exceptions, never silent ``None``; each message says what to try next.

These are ``typing.Protocol`` classes so wrappers (a retry or thread adapter) satisfy them
without inheriting. Nothing here imports a vendor SDK.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from fitngp.camera import Intrinsics

# ---------------------------------------------------------------------------------------------
# faults


class DriverFault(RuntimeError):
    """Any device fault. ``hint`` says what the operator should do."""

    hint: str = ""

    def __init__(self, message: str, hint: str | None = None):
        if hint is not None:
            self.hint = hint
        super().__init__(f"{message} — {self.hint}" if self.hint else message)


class ArmFault(DriverFault):
    """The arm cannot do what was asked."""

    hint = "check the arm and its controller, then resume"


class ProtectiveStop(ArmFault):
    """The controller raised a protective stop. Software never clears it."""

    hint = "clear the protective stop on the teach pendant, then resume"


class EmergencyStop(ArmFault):
    """The emergency stop is pressed."""

    hint = "release the emergency stop, power the arm on from the pendant, then resume"


class ArmDisconnected(ArmFault):
    """The connection to the controller is lost."""

    hint = "check the network cable and that the robot is in remote control mode, then resume"


class RemoteControlRequired(ArmFault):
    """The controller is in local mode: it refuses programs and commands from the network."""

    hint = ("on the teach pendant switch to Remote Control (the Local/Remote button at the top right; if it is "
            "missing: Settings → System → Remote Control → Enable first), then connect again")


class RegistersInUse(ArmFault):
    """A fieldbus adapter on the controller holds the RTDE input registers ur_rtde needs."""

    hint = ("on the teach pendant disable the EtherNet/IP, PROFINET and MODBUS client units (Installation → "
            "Fieldbus), or set arm.upper_range_registers: true to use registers 24–47, then connect again")


class ArmPoweredOff(ArmFault):
    """The arm is not powered on with its brakes released, so no program can run."""

    hint = ("on the teach pendant press the robot-mode button (bottom left), ON, then START to release the "
            "brakes, and connect again")


class StaleState(ArmDisconnected):
    """The controller stopped sending fresh state (timestamp frozen)."""

    hint = "the controller stopped answering; check the network and the controller, then resume"


class LimitViolation(ArmFault):
    """A command was refused before anything was sent: it breaks a joint, speed or workspace limit."""

    hint = "re-plan the motion within the configured limits"


class CameraFault(DriverFault):
    """The camera failed."""

    hint = "check the camera's cable, then resume"


class CameraTimeout(CameraFault):
    """No frame arrived within the capture timeout."""

    hint = "check the camera's USB cable and exposure settings, then resume"


class CameraDisconnected(CameraFault):
    """The camera is gone (unplugged or crashed)."""

    hint = "reconnect the camera, then resume"


class GripperFault(DriverFault):
    """The gripper failed (timeout, CRC error, fault register)."""

    hint = "check the gripper's power and serial adapter, then retry"


# ---------------------------------------------------------------------------------------------
# data types


class ArmStatus(str, enum.Enum):
    """What the arm is doing, from the controller's safety and robot-mode bits."""

    OK = "ok"
    """Connected, powered, idle, ready for a move."""
    MOVING = "moving"
    """Executing a move."""
    PROTECTIVE_STOP = "protective_stop"
    """Stopped by the controller's safety system; the operator must clear it on the pendant."""
    EMERGENCY_STOP = "emergency_stop"
    """The e-stop is pressed."""
    DISCONNECTED = "disconnected"
    """No (fresh) connection to the controller."""


@dataclass(frozen=True)
class JointState:
    """Joint positions (rad) and velocities (rad/s) at a controller timestamp (s)."""

    q: np.ndarray
    qd: np.ndarray
    timestamp: float


@dataclass(frozen=True)
class JointTrajectory:
    """A planned joint trajectory sampled at a fixed step.

    ``q``: (T, 6) rad, ``qd``/``qdd``: (T, 6), ``dt``: sample period, s. The first sample is
    the start configuration, the last the goal; the arm executes it sample by sample.
    """

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    dt: float

    @property
    def duration(self) -> float:
        return (len(self.q) - 1) * self.dt


@dataclass(frozen=True)
class MotionLimits:
    """Joint limits a trajectory must respect (each (6,) or a scalar broadcast)."""

    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray


@dataclass(frozen=True)
class Frame:
    """One captured image.

    ``image``: (H, W, 3) uint8 RGB; ``timestamp``: s (monotonic clock) at exposure start;
    ``exposure_us``: exposure time. ``info`` holds driver extras (e.g. the sim's ground truth).
    """

    image: np.ndarray
    timestamp: float
    exposure_us: float
    info: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# interfaces


@runtime_checkable
class Arm(Protocol):
    """A 6-axis arm.

    Lifecycle: ``connect()`` → use → ``close()`` (also a context manager). All methods raise
    :class:`ArmFault` subclasses, never return error values.
    """

    @property
    def is_connected(self) -> bool: ...

    def connect(self) -> None:
        """Blocks until connected (bounded by the config's timeout); raises ArmDisconnected."""

    def close(self) -> None:
        """Stops any motion and releases the connection. Safe to call twice."""

    def joint_state(self) -> JointState:
        """The latest joint state; raises StaleState if the data is older than allowed."""

    def joint_positions(self) -> np.ndarray:
        """(6,) rad, the latest joint positions (see joint_state)."""

    def tcp_pose(self) -> np.ndarray:
        """4×4 ``base_T_tcp`` as the controller reports it."""

    def execute(self, trajectory: JointTrajectory) -> None:
        """Blocks until the trajectory is done. Raises ProtectiveStop, EmergencyStop,
        ArmDisconnected, LimitViolation (checked before anything moves) or ArmFault if stopped."""

    def stop(self) -> None:
        """Stops the arm at once. Never blocks long, never raises, callable from any thread."""

    def status(self) -> ArmStatus:
        """The arm's status from its safety and mode bits. Does not raise."""


@runtime_checkable
class Camera(Protocol):
    """A camera. ``capture()`` returns a frame whose exposure started after the call."""

    @property
    def is_connected(self) -> bool: ...

    def connect(self) -> None:
        """Opens the device with locked focus/exposure/white balance; raises CameraFault."""

    def close(self) -> None:
        """Releases the device. Safe to call twice."""

    def intrinsics(self) -> Intrinsics:
        """The intrinsics at the output resolution."""

    def capture(self) -> Frame:
        """Blocks until a fresh frame arrives; raises CameraTimeout or CameraDisconnected."""


@runtime_checkable
class Gripper(Protocol):
    """A parallel gripper."""

    @property
    def is_connected(self) -> bool: ...

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def activate(self) -> None:
        """Activates (homes) the gripper; blocks until done; raises GripperFault."""

    def open(self) -> None:
        """Opens fully; blocks until done; raises GripperFault."""

    def grip(self, position: float = 1.0, speed: float = 1.0, force: float = 0.5) -> None:
        """Closes to ``position`` (0 open … 1 closed) at ``speed``/``force`` (0…1)."""
