"""Build the cell's drivers from the config: ``build_drivers(config) -> (arm, camera, gripper)``.

The simulated cell is one :class:`fitngp.sim.world.SimWorld` shared by :class:`SimArm` and
:class:`SimCamera` (the camera renders what the arm's TRUE pose implies); the arm exposes it as
``arm.world``. Real drivers come from ``fitngp.drivers.factory``, imported only in that branch so
no vendor SDK loads for a simulated cell. Nothing connects here.
"""

from __future__ import annotations

from typing import Any

from fitngp.errors import InputError


class SimGripper:
    """A simulated parallel gripper: instant, always succeeds, remembers its position (0 open … 1 closed)."""

    def __init__(self) -> None:
        self.is_connected = False
        self.active = False
        self.position = 0.0

    def connect(self) -> None:
        self.is_connected = True

    def close(self) -> None:
        self.is_connected = False

    def activate(self) -> None:
        self.active = True
        self.position = 0.0

    def open(self) -> None:
        self.position = 0.0

    def grip(self, position: float = 1.0, speed: float = 1.0, force: float = 0.5) -> None:
        self.position = float(min(max(position, 0.0), 1.0))


def build_sim_world(config: Any, scene: Any = None):
    """The simulated world of ``config`` (the scene is loaded by the camera on connect unless given)."""
    from fitngp.sim.world import SimWorld

    return SimWorld(config.sim, config.arm, config.camera, scene=scene)


def build_drivers(config: Any, world: Any = None) -> tuple[Any, Any, Any]:
    """(arm, camera, gripper or None) for ``config``, unconnected.

    ``arm.driver`` and ``camera.driver`` must both be 'sim' (one shared world) or both real.
    Raises InputError for a mixed cell.
    """
    arm_sim = config.arm.driver == "sim"
    cam_sim = config.camera.driver == "sim"
    if arm_sim != cam_sim:
        raise InputError(f"arm.driver is {config.arm.driver!r} but camera.driver is {config.camera.driver!r}: "
                         "the simulated arm and camera share one simulated world, so use 'sim' for both "
                         "(or real drivers for both)")
    gripper: Any = None
    if arm_sim:
        from fitngp.sim.arm import SimArm
        from fitngp.sim.camera import SimCamera

        world = build_sim_world(config) if world is None else world
        arm, camera = SimArm(world), SimCamera(world)
        if config.gripper.driver == "sim":
            gripper = SimGripper()
        elif config.gripper.driver != "none":
            gripper = _real(config)[2]
        return arm, camera, gripper
    return _real(config)


def _real(config: Any) -> tuple[Any, Any, Any]:
    from fitngp.drivers.factory import make_arm, make_camera, make_gripper

    gripper = SimGripper() if config.gripper.driver == "sim" else make_gripper(config.gripper)
    return make_arm(config.arm), make_camera(config.camera), gripper
