"""The real-driver factory: each config builds its driver, unconnected, and no vendor SDK is
imported until a driver connects (checked in a fresh interpreter, like harlequin's hygiene test)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from fitngp.drivers.config import ArmConfig, CameraConfig, GripperConfig
from fitngp.drivers.factory import make_arm, make_camera, make_gripper
from fitngp.errors import InputError


def test_builds_each_real_driver_unconnected():
    from fitngp.drivers.oak import OakCamera
    from fitngp.drivers.robotiq import RobotiqGripper
    from fitngp.drivers.ur import UrArm
    from fitngp.drivers.ur_process import UrArmProcess

    assert isinstance(make_arm(ArmConfig(driver="ur")), UrArmProcess)  # the default: ur_rtde in a child
    arm = make_arm(ArmConfig(driver="ur", host="10.0.0.5", isolate_process=False))
    cam = make_camera(CameraConfig(driver="oak"))
    grip = make_gripper(GripperConfig(driver="robotiq", port="/dev/ttyUSB3"))
    assert isinstance(arm, UrArm) and arm.cfg.host == "10.0.0.5" and not arm.is_connected
    assert isinstance(cam, OakCamera) and not cam.is_connected
    assert isinstance(grip, RobotiqGripper) and not grip.is_connected
    assert make_gripper(GripperConfig(driver="none")) is None
    from fitngp.drivers.robotiq_urcap import RobotiqUrcapGripper

    urcap = make_gripper(GripperConfig(driver="robotiq_urcap", urcap_host="10.0.0.5"))
    assert isinstance(urcap, RobotiqUrcapGripper) and not urcap.is_connected


@pytest.mark.parametrize("call", [lambda: make_arm(ArmConfig(driver="sim")),
                                  lambda: make_camera(CameraConfig(driver="sim")),
                                  lambda: make_gripper(GripperConfig(driver="sim"))])
def test_sim_drivers_are_not_built_here(call):
    with pytest.raises(InputError, match="built by the cell"):
        call()


def test_no_vendor_sdk_is_imported_until_a_driver_connects():
    code = """
import sys
from fitngp.drivers.config import ArmConfig, CameraConfig, GripperConfig
from fitngp.drivers.factory import make_arm, make_camera, make_gripper
make_arm(ArmConfig(driver="ur")); make_camera(CameraConfig(driver="oak"))
make_gripper(GripperConfig(driver="robotiq"))
loaded = sorted(m for m in ("rtde_control", "rtde_receive", "dashboard_client", "depthai", "serial", "fitngp.sim")
                if m in sys.modules)
print(",".join(loaded))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""


def test_the_real_cell_config_builds_real_drivers_through_the_cell():
    from fitngp.cell.drivers import build_drivers
    from fitngp.config import load_config
    from fitngp.drivers.oak import OakCamera
    from fitngp.drivers.robotiq import RobotiqGripper

    config = load_config(Path(__file__).resolve().parents[1] / "config" / "ur_oak.yaml")
    arm, camera, gripper = build_drivers(config)
    from fitngp.drivers.ur_process import UrArmProcess

    assert isinstance(arm, UrArmProcess) and isinstance(camera, OakCamera) and isinstance(gripper, RobotiqGripper)
    assert arm.cfg.frequency_hz == 500 and camera.cfg.resize_mode == "crop" and gripper.cfg.slave_id == 9
    assert not (arm.is_connected or camera.is_connected or gripper.is_connected)
