"""The simulated camera: the Camera protocol, rendering from the TRUE pose, injected timeouts."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fitngp.drivers.base import Camera, CameraDisconnected, CameraTimeout, Frame
from fitngp.drivers.config import ArmConfig, CameraConfig
from fitngp.sim.camera import SimCamera
from fitngp.sim.config import SimConfig, SimFaults
from fitngp.sim.world import SimWorld


def _world(timeout_at: int = -1) -> SimWorld:
    sim = SimConfig(faults=SimFaults(camera_timeout_at_view=timeout_at))
    return SimWorld(sim, ArmConfig(), CameraConfig(width=96, height=72))


def test_sim_camera_is_a_camera_and_renders_from_the_true_pose():
    world = _world()
    cam = SimCamera(world)
    assert isinstance(cam, Camera)
    assert not cam.is_connected
    with pytest.raises(CameraDisconnected):
        cam.capture()
    with cam:
        assert cam.is_connected and world.scene is not None and world.scene.name == "default"
        assert cam.intrinsics() == world.intrinsics
        world.time = 1.25
        f = cam.capture()
        assert isinstance(f, Frame) and f.image.shape == (72, 96, 3) and f.image.dtype == np.uint8
        assert f.timestamp == 1.25 and f.exposure_us == world.camera.exposure_us
        np.testing.assert_array_equal(f.info["base_T_cam_true"], world.true_base_T_cam())
        assert f.info["view"] == 0
        truth = cam.last_render  # ground truth of that capture
        np.testing.assert_array_equal(truth.rgb, f.image)
        assert truth.depth.shape == (72, 96) and np.isfinite(truth.depth).any()
        # the camera sees the TRUE pose: it differs from the nominal (believed) one by mm
        believed = world.nominal_kin.fk(world.q) @ world.truth.tcp_T_cam_nominal
        assert 0.1 < np.linalg.norm(believed[:3, 3] - f.info["base_T_cam_true"][:3, 3]) * 1000 < 50
        assert cam.capture().info["view"] == 1
    assert not cam.is_connected
    cam.close()  # twice is fine


def test_injected_timeout_fires_once_at_the_chosen_capture():
    cam = SimCamera(_world(timeout_at=1))
    cam.connect()
    cam.capture()
    with pytest.raises(CameraTimeout, match="view 1"):
        cam.capture()
    f = cam.capture()
    assert f.info["view"] == 2
    cam.close()


def test_unknown_scene_is_a_clear_error():
    from fitngp.errors import InputError

    world = _world()
    world.sim = dataclasses.replace(world.sim, scene="no_such_scene")
    with pytest.raises(InputError, match="unknown scene 'no_such_scene'"):
        SimCamera(world).connect()


def test_the_render_cache_gives_back_the_same_image_and_never_a_stale_one(tmp_path, monkeypatch):
    sim = SimConfig(render_cache=str(tmp_path / "cache"))
    renders = []

    def counting(cam):
        real = cam._renderer.render

        def render(*a, **k):
            renders.append(1)
            return real(*a, **k)

        monkeypatch.setattr(cam._renderer, "render", render)

    first = SimWorld(sim, ArmConfig(), CameraConfig(width=96, height=72))
    with SimCamera(first) as cam:
        counting(cam)
        a = cam.capture().image
    assert len(renders) == 1 and len(list((tmp_path / "cache").glob("*.npy"))) == 1
    # a fresh process at the same pose and view: read back, not rendered
    again = SimWorld(sim, ArmConfig(), CameraConfig(width=96, height=72))
    with SimCamera(again) as cam:
        counting(cam)
        b = cam.capture().image
    assert len(renders) == 1
    np.testing.assert_array_equal(a, b)
    # another noise seed (or scene, renderer, pose) is another image: rendered, not read back
    other = SimWorld(dataclasses.replace(sim, seed=1), ArmConfig(), CameraConfig(width=96, height=72))
    with SimCamera(other) as cam:
        counting(cam)
        c = cam.capture().image
    assert len(renders) == 2 and not np.array_equal(a, c)
    moved = SimWorld(sim, ArmConfig(), CameraConfig(width=96, height=72))
    moved.q = moved.q + 0.01
    with SimCamera(moved) as cam:
        counting(cam)
        cam.capture()
    assert len(renders) == 3 and len(list((tmp_path / "cache").glob("*.npy"))) == 3
