"""Build the REAL drivers from their configs. The simulated ones are built by the cell
(``fitngp.cell.drivers``), which shares one simulated world between arm and camera.

Each branch imports its own driver module only, and the driver modules import their vendor
SDK only when they connect, so building a UR arm never loads depthai and nothing here loads
ur_rtde, depthai or pyserial at import time (checked by tests/test_driver_factory.py).
Nothing connects here.
"""

from __future__ import annotations

from typing import Any

from fitngp.drivers.config import ArmConfig, CameraConfig, GripperConfig
from fitngp.errors import InputError


def make_arm(cfg: ArmConfig) -> Any:
    """A real ``Arm`` for ``cfg.driver`` ('ur'), unconnected: ``UrArmProcess`` (ur_rtde in a child
    process) or, with ``isolate_process: false``, ``UrArm`` in this process. Raises InputError for 'sim'."""
    if cfg.driver == "ur":
        if cfg.isolate_process:  # ur_rtde in a child process (fitngp/drivers/ur_process.py)
            from fitngp.drivers.ur_process import UrArmProcess

            return UrArmProcess(cfg)
        from fitngp.drivers.ur import UrArm

        return UrArm(cfg)
    raise InputError(f"arm.driver {cfg.driver!r} is not a real driver: the simulated arm is built by the cell "
                     "(fitngp.cell.drivers); real drivers: 'ur'")


def make_camera(cfg: CameraConfig) -> Any:
    """A real ``Camera`` for ``cfg.driver`` ('oak'), unconnected. Raises InputError for 'sim'."""
    if cfg.driver == "oak":
        from fitngp.drivers.oak import OakCamera

        return OakCamera(cfg)
    raise InputError(f"camera.driver {cfg.driver!r} is not a real driver: the simulated camera is built by the "
                     "cell (fitngp.cell.drivers); real drivers: 'oak'")


def make_gripper(cfg: GripperConfig) -> Any:
    """A real ``Gripper`` for ``cfg.driver`` ('robotiq': Modbus RTU; 'robotiq_urcap': the URCap's socket),
    unconnected; None for 'none'.
    Raises InputError for 'sim'."""
    if cfg.driver == "robotiq":
        from fitngp.drivers.robotiq import RobotiqGripper

        return RobotiqGripper(cfg)
    if cfg.driver == "robotiq_urcap":
        from fitngp.drivers.robotiq_urcap import RobotiqUrcapGripper

        return RobotiqUrcapGripper(cfg)
    if cfg.driver == "none":
        return None
    raise InputError(f"gripper.driver {cfg.driver!r} is not a real driver: the simulated gripper is built by the "
                     "cell (fitngp.cell.drivers); real drivers: 'robotiq', 'robotiq_urcap'")
