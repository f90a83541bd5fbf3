"""A stand-in for the ``depthai`` module where a device is needed, built from depthai's REAL
host-side pieces: frames are real ``dai.ImgFrame`` objects (timestamps, exposure, pixel data),
queues are real ``dai.MessageQueue`` objects (timeouts, closing), controls real
``dai.CameraControl``, calibration a real ``dai.CalibrationHandler``. Only the device, the
pipeline and the Camera node (which need hardware) are faked, with depthai 3's signatures.

A :class:`Board` is one plugged-in camera: its calibration, its sensor's modes (``build`` refuses
any other ``sensorResolution``, as depthai does), whether another program has booted it (then it
is missing from ``getAllAvailableDevices`` and listed booted by ``getAllConnectedDevices``), how
long it takes to re-enumerate after a close, and ``unplug()``.
The Camera node streams frames at the requested fps with the exposure of its initial control;
each frame's timestamp is the END of exposure (as on the device), so START = end − exposure.
"""

from __future__ import annotations

import datetime
import threading
import time
from types import SimpleNamespace

import depthai as dai
import numpy as np

IMX378_MODES = ((4056, 3040, 1.0, 30.0), (3840, 2160, 1.0, 42.0), (1920, 1080, 1.0, 60.0), (1352, 1012, 1.0, 52.0))
"""The colour sensor of most OAKs (width, height, min fps, max fps)."""


class Board:
    def __init__(self, device_id: str = "18443010D1A2B3C4D5", calib_size=(3840, 2160), lens_position: int = 132,
                 sensor_modes=IMX378_MODES, reenumerate_s: float = 0.0):
        self.device_id = device_id
        self.sensor_modes = tuple(sensor_modes)
        self.reenumerate_s = reenumerate_s
        self.absent_until = 0.0  # re-enumerating after a close until then
        self.calib = dai.CalibrationHandler()
        w, h = calib_size
        sock = dai.CameraBoardSocket.CAM_A
        self.calib.setCameraIntrinsics(sock, [[3000.0, 0, 1915.5], [0, 3002.0, 1083.25], [0, 0, 1]], w, h)
        self.calib.setDistortionCoefficients(sock, [0.11, -0.21, 0.001, -0.002, 0.05] + [0.0] * 9)
        self.calib.setLensPosition(sock, lens_position)
        self.busy = False
        self.lost = threading.Event()
        self.streaming = True  # False: the sensor delivers nothing (a stuck ISP)
        self.opened = 0
        self.closed = 0

    def unplug(self) -> None:
        self.lost.set()

    def visible(self) -> bool:
        return not self.lost.is_set() and time.monotonic() >= self.absent_until

    def features(self) -> list[dai.CameraFeatures]:
        f = dai.CameraFeatures()
        f.socket = dai.CameraBoardSocket.CAM_A
        f.width, f.height = self.sensor_modes[0][:2]
        configs = []
        for w, h, lo, hi in self.sensor_modes:
            c = dai.CameraSensorConfig()
            c.width, c.height, c.minFps, c.maxFps = w, h, lo, hi
            configs.append(c)
        f.configs = configs
        return [f]


class _Info:
    def __init__(self, board: Board):
        self.board = board
        self.name = "1.1.3"
        self.state = dai.XLinkDeviceState.X_LINK_BOOTED if board.busy else dai.XLinkDeviceState.X_LINK_UNBOOTED

    def getDeviceId(self) -> str:
        return self.board.device_id


class _ControlInput:
    def __init__(self):
        self.queue = dai.MessageQueue("control", 16, False)

    def createInputQueue(self, maxSize: int = 16, blocking: bool = False) -> dai.MessageQueue:
        return self.queue


class _Output:
    def __init__(self, node: _CameraNode, size, type_, resize_mode, fps):
        self.node, self.size, self.type, self.resize_mode, self.fps = node, size, type_, resize_mode, fps
        self.queue: dai.MessageQueue | None = None

    def createOutputQueue(self, maxSize: int = 16, blocking: bool = False) -> dai.MessageQueue:
        self.queue = dai.MessageQueue("frames", maxSize, blocking)
        self.queue_args = (maxSize, blocking)
        return self.queue


class _CameraNode:
    def __init__(self, pipeline: _Pipeline):
        self.pipeline = pipeline
        self.initialControl = dai.CameraControl()
        self.inputControl = _ControlInput()
        self.outputs: list[_Output] = []
        self.socket = None
        self.sensor_resolution = None
        self.sensor_fps = None

    def build(self, boardSocket=None, sensorResolution=None, sensorFps=None) -> _CameraNode:
        modes = [(w, h) for w, h, *_ in self.pipeline.device.board.sensor_modes]
        if sensorResolution is not None and tuple(sensorResolution) not in modes:
            # depthai throws for a resolution that is not exactly a mode of the sensor
            raise RuntimeError(f"Camera: no sensor config for resolution {tuple(sensorResolution)}")
        self.socket, self.sensor_resolution, self.sensor_fps = boardSocket, sensorResolution, sensorFps
        return self

    def requestOutput(self, size, type=None, resizeMode=dai.ImgResizeMode.CROP, fps=None,  # noqa: A002
                      enableUndistortion=None, alphaScaling=None) -> _Output:
        out = _Output(self, size, type, resizeMode, fps)
        self.outputs.append(out)
        return out


class _Pipeline:
    def __init__(self, device: _Device):
        self.device = device
        self.nodes: list[_CameraNode] = []
        self.running = False
        self.stop_on_loss = None
        self._thread: threading.Thread | None = None
        device.board.pipelines.append(self)

    def create(self, node_cls):
        node = _CameraNode(self)
        self.nodes.append(node)
        return node

    def setStopOnDeviceLoss(self, stop: bool) -> None:
        self.stop_on_loss = stop

    def start(self) -> None:
        self.running = True
        self._thread = threading.Thread(target=self._stream, daemon=True, name="fake-oak")
        self._thread.start()

    def isRunning(self) -> bool:
        return self.running

    def stop(self) -> None:
        self.running = False
        if self._thread is not None:
            self._thread.join(timeout=1.0)

    def _stream(self) -> None:
        node = self.nodes[0]
        out = node.outputs[0]
        board = self.device.board
        w, h = out.size
        period = 1.0 / (out.fps or 30.0)
        seq = 0
        bgr = np.zeros((h, w, 3), np.uint8)
        bgr[..., 2] = 200  # red in BGR
        bgr[0, 0] = (10, 20, 30)
        while self.running:
            t_next = time.monotonic() + period
            if board.lost.is_set():  # X_LINK_ERROR: depthai closes the queues and stops
                out.queue.close()
                node.inputControl.queue.close()
                self.running = False
                return
            if board.streaming:
                exposure_us = node.initialControl.getExposureTime().total_seconds() * 1e6 or 20000
                f = dai.ImgFrame()
                f.setCvFrame(bgr, dai.ImgFrame.Type.RGB888i)
                f.cam.exposureTimeUs = int(exposure_us)
                f.cam.sensitivityIso = int(node.initialControl.getSensitivity())
                f.cam.lensPosition = int(node.initialControl.getLensPosition())
                f.setSequenceNum(seq)
                f.setTimestamp(datetime.timedelta(seconds=time.monotonic()))  # end of exposure
                seq += 1
                out.queue.send(f)
            time.sleep(max(0.0, t_next - time.monotonic()))


class _Device:
    boards: list[Board] = []

    def __init__(self, info: _Info):
        board = info.board
        if board.busy:
            raise RuntimeError("Failed to connect to device, error message: X_LINK_DEVICE_ALREADY_IN_USE")
        self.board = board
        board.opened += 1
        board.pipelines = []
        self.reconnection_attempts = None
        self._closed = False

    @classmethod
    def getAllAvailableDevices(cls) -> list[_Info]:
        return [_Info(b) for b in cls.boards if b.visible() and not b.busy]

    @classmethod
    def getAllConnectedDevices(cls) -> list[_Info]:
        return [_Info(b) for b in cls.boards if b.visible()]

    def getConnectedCameraFeatures(self) -> list[dai.CameraFeatures]:
        return self.board.features()

    def readCalibration(self) -> dai.CalibrationHandler:
        return self.board.calib

    def setMaxReconnectionAttempts(self, maxAttempts: int, callback=None) -> None:
        self.reconnection_attempts = maxAttempts

    def isClosed(self) -> bool:
        return self._closed or self.board.lost.is_set()

    def close(self) -> None:
        self._closed = True
        self.board.closed += 1
        self.board.absent_until = time.monotonic() + self.board.reenumerate_s  # it reboots


def fake_dai(*boards: Board) -> SimpleNamespace:
    """A depthai stand-in with these boards plugged in."""
    device_cls = type("Device", (_Device,), {"boards": list(boards)})
    return SimpleNamespace(
        Device=device_cls, Pipeline=_Pipeline, node=SimpleNamespace(Camera=_CameraNode),
        CameraBoardSocket=dai.CameraBoardSocket, ImgFrame=dai.ImgFrame, ImgResizeMode=dai.ImgResizeMode,
        CameraExposureOffset=dai.CameraExposureOffset, CameraControl=dai.CameraControl,
        MessageQueue=dai.MessageQueue, CalibrationHandler=dai.CalibrationHandler)
