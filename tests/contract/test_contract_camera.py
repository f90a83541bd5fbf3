"""The ``Camera`` contract: what every camera driver does, whatever is behind it.

Runs against the simulated camera (SimWorld + SimCamera) always, against the OAK driver over
its depthai stand-in (real depthai host pieces, fake device) always, and against a real OAK when
``FITNGP_OAK`` is set (``1`` for the first device found, or a device id / IP; skipped otherwise,
with the reason shown).
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from fitngp.camera import Intrinsics
from fitngp.drivers.base import Camera, CameraDisconnected
from fitngp.drivers.config import CameraConfig

OAK = os.environ.get("FITNGP_OAK", "")
SIZE = (160, 120)  # small: the simulated camera renders on the CPU


def _sim_camera():
    from fitngp.drivers.config import ArmConfig
    from fitngp.sim.camera import SimCamera
    from fitngp.sim.config import SimConfig
    from fitngp.sim.world import SimWorld

    world = SimWorld(SimConfig(), ArmConfig(), CameraConfig(width=SIZE[0], height=SIZE[1]))
    return SimCamera(world), SIZE, False


def _oak_fake_camera():
    from contract.fake_depthai import Board, fake_dai
    from fitngp.drivers.oak import OakCamera

    cfg = CameraConfig(driver="oak", width=SIZE[0], height=SIZE[1], fps=30.0, capture_timeout_s=1.0)
    return OakCamera(cfg, dai=fake_dai(Board())), SIZE, True


def _oak_hardware_camera():
    from fitngp.drivers.oak import OakCamera

    cfg = CameraConfig(driver="oak", device_id="" if OAK == "1" else OAK)
    return OakCamera(cfg), (cfg.width, cfg.height), True


@pytest.fixture(scope="module", params=[
    pytest.param(_sim_camera, id="sim"),
    pytest.param(_oak_fake_camera, id="oak-fake"),
    pytest.param(_oak_hardware_camera, id="oak-hardware", marks=[
        pytest.mark.hardware,
        pytest.mark.skipif(not OAK, reason="set FITNGP_OAK=1 (or a device id) to run on a real OAK")]),
])
def camera(request):
    cam, size, monotonic = request.param()
    cam.connect()
    yield cam, size, monotonic
    cam.close()


def test_implements_the_protocol(camera):
    cam, _, _ = camera
    assert isinstance(cam, Camera)
    assert cam.is_connected


def test_intrinsics_at_the_output_resolution(camera):
    cam, (w, h), _ = camera
    K = cam.intrinsics()
    assert isinstance(K, Intrinsics)
    assert (K.width, K.height) == (w, h)
    assert K.fx > 0 and K.fy > 0 and 0 < K.cx < w and 0 < K.cy < h
    assert len(K.dist) in (4, 5, 8, 12, 14)  # lengths OpenCV accepts


def test_capture_is_an_rgb_frame_of_that_size(camera):
    cam, (w, h), monotonic = camera
    t_call = time.monotonic()
    f = cam.capture()
    assert f.image.shape == (h, w, 3) and f.image.dtype == np.uint8
    assert f.exposure_us > 0 and np.isfinite(f.timestamp)
    if monotonic:  # real cameras stamp the exposure start on time.monotonic()'s clock
        assert f.timestamp >= t_call
    g = cam.capture()
    assert g.timestamp >= f.timestamp


def test_close_is_idempotent_and_capture_then_says_disconnected(camera):
    cam, _, _ = camera
    cam.close()
    cam.close()
    assert not cam.is_connected
    with pytest.raises(CameraDisconnected):
        cam.capture()
    cam.connect()  # and it connects again
    assert cam.is_connected
