"""The OAK driver: depthai's real host-side pieces (CalibrationHandler, CameraControl, ImgFrame,
MessageQueue) wherever they work without a device, and a device/pipeline stand-in with depthai 3's
signatures (tests/contract/fake_depthai.py) where a device is needed."""

from __future__ import annotations

import time

import depthai as dai
import numpy as np
import pytest
from contract.fake_depthai import Board, fake_dai

from fitngp.drivers.base import CameraDisconnected, CameraFault, CameraTimeout
from fitngp.drivers.config import CameraConfig
from fitngp.drivers.oak import OakCamera, lock_controls, opencv_distortion, output_intrinsics

CAM_A = dai.CameraBoardSocket.CAM_A


def cfg(**kw) -> CameraConfig:
    base = dict(driver="oak", width=640, height=480, exposure_us=8000, iso=400, fps=30.0, capture_timeout_s=1.0)
    base.update(kw)
    return CameraConfig(**base)


# --- finding devices ------------------------------------------------------------------------


def test_missing_device_is_a_clear_message_within_a_second():
    """Real depthai, no such device: CameraDisconnected at once, not the ~11 s dai.Device() hang."""
    cam = OakCamera(cfg(device_id="19443010FFFFFFFFFF"))  # an id no plugged camera has
    t0 = time.monotonic()
    with pytest.raises(CameraDisconnected, match="not found") as err:
        cam.connect()
    assert time.monotonic() - t0 < 1.0
    assert "plug the camera in" in str(err.value)
    assert not cam.is_connected


def test_no_device_at_all_says_so():
    cam = OakCamera(cfg(), dai=fake_dai())
    with pytest.raises(CameraDisconnected, match="no OAK camera found"):
        cam.connect()


def test_busy_device_is_disconnected_with_a_hint():
    board = Board()
    board.busy = True
    with pytest.raises(CameraDisconnected, match="another program"):
        OakCamera(cfg(), dai=fake_dai(board)).connect()


def test_device_id_selects_the_board():
    a, b = Board("AAAA"), Board("BBBB")
    cam = OakCamera(cfg(device_id="BBBB", white_balance_k=5000), dai=fake_dai(a, b))
    cam.connect()
    try:
        assert cam.device_id == "BBBB" and b.opened == 1 and a.opened == 0
    finally:
        cam.close()


# --- intrinsics from the calibration (real CalibrationHandler) -----------------------------


def test_crop_intrinsics_follow_uniform_scale_and_centred_crop():
    board = Board(calib_size=(3840, 2160))
    K, W, H = board.calib.getDefaultIntrinsics(CAM_A)
    intr = output_intrinsics(K, (W, H), (640, 480), "crop", (0.0,) * 5)
    s = 480 / 2160  # height limits: 3840·s = 853.3 px wide, 106.7 px cut from each side
    assert intr.fx == pytest.approx(3000 * s) and intr.fy == pytest.approx(3002 * s)
    assert intr.cx == pytest.approx((1915.5 + 0.5) * s - 0.5 - (3840 * s - 640) / 2)
    assert intr.cy == pytest.approx((1083.25 + 0.5) * s - 0.5)
    assert (intr.width, intr.height) == (640, 480)


def test_stretch_intrinsics_agree_with_depthais_own_scaling():
    board = Board(calib_size=(3840, 2160))
    K, W, H = board.calib.getDefaultIntrinsics(CAM_A)
    ours = output_intrinsics(K, (W, H), (640, 480), "stretch", (0.0,) * 5)
    theirs = np.asarray(board.calib.getCameraIntrinsics(CAM_A, 640, 480, keepAspectRatio=False))
    assert ours.fx == pytest.approx(theirs[0, 0], rel=1e-6) and ours.fy == pytest.approx(theirs[1, 1], rel=1e-6)
    # depthai scales c without the pixel-centre shift; the project uses it: half a pixel at most
    assert abs(ours.cx - theirs[0, 2]) < 0.5 and abs(ours.cy - theirs[1, 2]) < 0.5


def test_distortion_is_opencv_order_with_the_shortest_exact_model():
    board = Board()
    assert opencv_distortion(board.calib.getDistortionCoefficients(CAM_A)) == pytest.approx(
        (0.11, -0.21, 0.001, -0.002, 0.05), abs=1e-7)
    assert len(opencv_distortion([0.1, 0, 0, 0, 0, 0.3] + [0.0] * 8)) == 8
    assert len(opencv_distortion([0.1] + [0.0] * 12 + [0.01])) == 14


def test_lock_controls_on_a_real_camera_control():
    ctrl = lock_controls(dai.CameraControl(), dai, lens_position=132, exposure_us=8000, iso=400, white_balance_k=5200)
    assert ctrl.getLensPosition() == 132
    assert ctrl.getExposureTime().total_seconds() == pytest.approx(0.008)
    assert ctrl.getSensitivity() == 400
    assert ctrl.autoFocusMode == dai.CameraControl.AutoFocusMode.OFF


def test_exposure_longer_than_a_frame_is_refused_before_opening_anything():
    board = Board()
    with pytest.raises(CameraFault, match="does not fit"):
        OakCamera(cfg(exposure_us=33000, fps=60.0), dai=fake_dai(board)).connect()
    assert board.opened == 0


# --- the pipeline, capture, device loss -----------------------------------------------------


@pytest.fixture
def board_cam():
    board = Board(lens_position=141)
    cam = OakCamera(cfg(), dai=fake_dai(board))
    cam.connect()
    yield board, cam
    cam.close()


def test_pipeline_is_fixed_and_locked_at_the_calibration(board_cam):
    board, cam = board_cam
    (pipeline,) = board.pipelines
    node = pipeline.nodes[0]
    assert node.socket == CAM_A and node.sensor_resolution == (3840, 2160)  # the calibration's size
    out = node.outputs[0]
    assert out.size == (640, 480) and out.resize_mode == dai.ImgResizeMode.CROP
    assert out.type == dai.ImgFrame.Type.RGB888i and out.queue_args == (1, False)
    ctrl = node.initialControl
    assert ctrl.getLensPosition() == 141 == cam.lens_position  # the calibration's lens position
    assert ctrl.autoFocusMode == dai.CameraControl.AutoFocusMode.OFF
    assert ctrl.getExposureTime().total_seconds() == pytest.approx(0.008) and ctrl.getSensitivity() == 400
    sent = node.inputControl.queue.tryGet()  # after the warm-up: auto white balance locked
    assert sent is not None and sent.awbLockMode
    assert pipeline.device.reconnection_attempts == 0 and pipeline.stop_on_loss is True
    K = cam.intrinsics()
    assert (K.width, K.height) == (640, 480) and K.fx == pytest.approx(3000 * 480 / 2160)


def test_capture_returns_a_frame_exposed_after_the_request(board_cam):
    _, cam = board_cam
    t_settled = time.monotonic() + 0.05  # the arm settles 50 ms from now
    frame = cam.capture(after=t_settled)
    assert frame.timestamp >= t_settled  # the exposure STARTED after the arm settled
    assert frame.exposure_us == pytest.approx(8000)
    assert frame.image.shape == (480, 640, 3) and frame.image.dtype == np.uint8
    assert tuple(frame.image[1, 1]) == (200, 0, 0)  # RGB (the device frame is BGR-converted back)
    assert tuple(frame.image[0, 0]) == (30, 20, 10)
    assert frame.info["lens_position"] == 141
    later = cam.capture()
    assert later.timestamp > frame.timestamp and later.info["sequence"] > frame.info["sequence"]


def test_no_frames_is_a_timeout_within_the_limit(board_cam):
    board, cam = board_cam
    board.streaming = False
    t0 = time.monotonic()
    with pytest.raises(CameraTimeout):
        cam.capture()
    assert time.monotonic() - t0 < cam.cfg.capture_timeout_s + 1.0


def test_device_loss_is_camera_disconnected(board_cam):
    board, cam = board_cam
    cam.capture()
    board.unplug()
    with pytest.raises(CameraDisconnected):
        cam.capture()
    assert not cam.is_connected


def test_close_releases_the_device_and_is_idempotent(board_cam):
    board, cam = board_cam
    cam.close()
    cam.close()
    assert board.closed == 1 and not board.pipelines[0].running
    with pytest.raises(CameraDisconnected):
        cam.capture()


def test_configured_lens_position_overrides_the_calibration():
    board = Board(lens_position=141)
    cam = OakCamera(cfg(lens_position=90, white_balance_k=5000), dai=fake_dai(board))
    cam.connect()
    try:
        assert board.pipelines[0].nodes[0].initialControl.getLensPosition() == 90 == cam.lens_position
    finally:
        cam.close()


# --- sensor modes, busy, re-enumeration (first contact with a real OAK) ------------------------


def test_the_fake_sensor_refuses_a_resolution_that_is_not_one_of_its_modes():
    """As depthai does: Camera.build(sensorResolution=...) must be exactly a mode of the sensor."""
    d = fake_dai(Board())
    device = d.Device(d.Device.getAllAvailableDevices()[0])
    node = d.Pipeline(device).create(d.node.Camera)
    with pytest.raises(RuntimeError, match="no sensor config"):
        node.build(CAM_A, sensorResolution=(1280, 720))
    node.build(CAM_A, sensorResolution=(1920, 1080))


@pytest.mark.parametrize("calib_size, fps, mode", [
    ((3840, 2160), 30.0, (3840, 2160)),  # a mode itself
    ((1280, 720), 30.0, (1920, 1080)),  # 16:9, not a mode: the nearest 16:9 mode
    ((800, 600), 30.0, (1352, 1012)),  # 4:3: the binned 4:3 mode
    ((3840, 2160), 60.0, (1920, 1080)),  # 4K runs at most 42 fps: the 16:9 mode that runs 60
])
def test_the_sensor_runs_the_nearest_of_its_own_modes_and_says_which(calib_size, fps, mode, caplog):
    board = Board(calib_size=calib_size)
    cam = OakCamera(cfg(fps=fps, exposure_us=8000, white_balance_k=5000), dai=fake_dai(board))
    with caplog.at_level("INFO", logger="fitngp.drivers.oak"):
        cam.connect()
    try:
        assert cam.sensor_mode == mode == board.pipelines[0].nodes[0].sensor_resolution
        if mode != calib_size:
            assert f"sensor mode {mode[0]}×{mode[1]}" in caplog.text
        K, W, H = board.calib.getDefaultIntrinsics(CAM_A)  # same aspect ratio: the calibration's K carries over
        assert cam.intrinsics().fx == pytest.approx(output_intrinsics(K, (W, H), (640, 480), "crop", (0.0,) * 5).fx)
    finally:
        cam.close()


def test_a_calibration_no_sensor_mode_matches_is_refused_with_the_modes():
    board = Board(calib_size=(1000, 1000))
    cam = OakCamera(cfg(white_balance_k=5000), dai=fake_dai(board))
    with pytest.raises(CameraFault, match="4056×3040") as err:
        cam.connect()
    assert "recalibrate" in str(err.value)
    assert board.closed == board.opened == 1  # released


def test_busy_is_not_missing_and_is_said_at_once():
    board = Board()
    board.busy = True  # another program booted it: not in getAllAvailableDevices
    d = fake_dai(board)
    assert d.Device.getAllAvailableDevices() == []
    t0 = time.monotonic()
    with pytest.raises(CameraDisconnected, match="busy: opened by another program") as err:
        OakCamera(cfg(device_id=board.device_id), dai=d).connect()
    assert "not found" not in str(err.value) and time.monotonic() - t0 < 0.5


def test_connect_after_close_waits_for_the_camera_to_re_enumerate():
    board = Board(reenumerate_s=0.6)
    cam = OakCamera(cfg(white_balance_k=5000), dai=fake_dai(board))
    cam.connect()
    cam.close()
    t0 = time.monotonic()
    cam.connect()  # the camera is away for 0.6 s: waited for, not "plug it in"
    try:
        assert time.monotonic() - t0 >= 0.5 and cam.is_connected and board.opened == 2
    finally:
        cam.close()


def test_a_camera_that_does_not_come_back_is_reported_after_the_timeout():
    board = Board(reenumerate_s=30.0)
    cam = OakCamera(cfg(white_balance_k=5000, reenumerate_timeout_s=0.4), dai=fake_dai(board))
    cam.connect()
    cam.close()
    t0 = time.monotonic()
    with pytest.raises(CameraDisconnected, match="did not re-enumerate within 0.4 s"):
        cam.connect()
    assert 0.3 < time.monotonic() - t0 < 1.5
