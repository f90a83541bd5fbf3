"""Luxonis OAK camera through depthai 3 (the v3 ``Camera`` node).

What this driver does, and why (HARDWARE.md, checked on depthai 3.12):

* Finding a device never blocks: ``dai.Device.getAllAvailableDevices()`` lists USB and network
  devices in well under a second, while ``dai.Device()`` / ``dai.Pipeline()`` with no device
  raise only after ~11 s. A missing or busy device is a :class:`CameraDisconnected` that says
  what was found.
* Fixed geometry: the sensor runs at the resolution its calibration was made at
  (``getDefaultIntrinsics``), pinned with ``build(socket, sensorResolution=...)`` so that the
  node cannot pick a differently cropped sensor mode, and the output is ``width``×``height``
  with the configured resize mode. The intrinsics are the calibration's, transformed by that
  same resize (crop: uniform scale + centred crop; stretch: per-axis scale), pixel-centre
  convention; distortion is the calibration's (OpenCV order, see :func:`opencv_distortion`).
* Locked imaging for a scan: autofocus off and the lens at the calibration's lens position
  (so K stays valid), manual exposure and ISO, white balance either manual (``white_balance_k``)
  or auto for a short warm-up and then locked.
* The v3 node has no still output: :meth:`OakCamera.capture` takes frames from a
  ``maxSize=1, blocking=False`` queue and returns the first whose exposure STARTED
  (``getTimestamp(dai.CameraExposureOffset.START)``, on ``time.monotonic()``'s clock) after the
  requested time — after the arm settled, not a frame exposed while it moved.
* Device loss (unplugged, crashed: X_LINK_ERROR) surfaces as RuntimeError, a closed queue
  (``MessageQueue.QueueException``) or a stopped pipeline; all become CameraDisconnected.
  depthai's automatic reconnection is turned off so a loss is never hidden mid-scan.

``depthai`` is imported only here (in :func:`_import_depthai`); tests pass a stand-in module.
"""

from __future__ import annotations

import datetime
import logging
import time
from typing import Any

import numpy as np

from fitngp.camera import Intrinsics
from fitngp.drivers.base import CameraDisconnected, CameraFault, CameraTimeout, Frame
from fitngp.drivers.config import CameraConfig

log = logging.getLogger(__name__)

AWB_WARMUP_FRAMES = 10  # auto white balance converges within a few frames; then it is locked


def _import_depthai() -> Any:
    try:
        import depthai
    except ImportError as e:  # pragma: no cover - depends on the install
        raise CameraFault(f"depthai is not installed ({e})", hint="pip install depthai") from e
    return depthai


def opencv_distortion(coeffs: list[float]) -> tuple[float, ...]:
    """depthai's perspective coefficients ``[k1,k2,p1,p2,k3,k4,k5,k6,s1,s2,s3,s4,τx,τy]`` are
    OpenCV's order already. Return the 5-term model when the higher terms are zero (most OAK
    calibrations), else 8 (rational) or all 14 — every length OpenCV accepts."""
    c = [float(x) for x in coeffs] + [0.0] * max(0, 14 - len(coeffs))
    if not any(abs(x) > 1e-12 for x in c[5:]):
        return tuple(c[:5])
    if not any(abs(x) > 1e-12 for x in c[8:]):
        return tuple(c[:8])
    return tuple(c[:14])


def output_intrinsics(K: list[list[float]], calib_size: tuple[int, int], out_size: tuple[int, int],
                      resize_mode: str, dist: tuple[float, ...]) -> Intrinsics:
    """The calibration's K at ``calib_size`` carried through the node's resize to ``out_size``.

    crop: scale both axes by ``max(w/W, h/H)`` and cut the overflow equally from both sides;
    stretch: scale each axis on its own. Pixel-centre convention (``(c + 0.5)·s − 0.5``).
    """
    (W, H), (w, h) = calib_size, out_size
    fx, fy, cx, cy = K[0][0], K[1][1], K[0][2], K[1][2]
    if resize_mode == "crop":
        s = max(w / W, h / H)
        sx = sy = s
        ox, oy = (W * s - w) / 2.0, (H * s - h) / 2.0
    elif resize_mode == "stretch":
        sx, sy, ox, oy = w / W, h / H, 0.0, 0.0
    else:
        raise CameraFault(f"resize mode {resize_mode!r} is not supported", hint="use 'crop' or 'stretch'")
    return Intrinsics(fx=fx * sx, fy=fy * sy, cx=(cx + 0.5) * sx - 0.5 - ox, cy=(cy + 0.5) * sy - 0.5 - oy,
                      width=w, height=h, dist=dist)


def lock_controls(ctrl: Any, dai: Any, lens_position: int, exposure_us: int, iso: int,
                  white_balance_k: int) -> Any:
    """Apply the scan's locked settings to a ``dai.CameraControl``; returns it."""
    ctrl.setAutoFocusMode(dai.CameraControl.AutoFocusMode.OFF)
    ctrl.setManualFocus(int(lens_position))
    ctrl.setManualExposure(int(exposure_us), int(iso))
    if white_balance_k:
        ctrl.setManualWhiteBalance(int(white_balance_k))
    return ctrl


class OakCamera:
    """An OAK camera's colour sensor. Implements ``Camera``."""

    def __init__(self, cfg: CameraConfig, dai: Any = None):
        self.cfg = cfg
        self._dai = dai
        self._device: Any = None
        self._pipeline: Any = None
        self._queue: Any = None
        self._control_queue: Any = None
        self._intrinsics: Intrinsics | None = None
        self._locked_since = 0.0
        self.lens_position: int | None = None
        self.device_id = ""
        self.frame_intrinsics: np.ndarray | None = None
        """K reported by the first frame's own transformation (a cross-check), if any."""

    # --- lifecycle --------------------------------------------------------------------------

    @property
    def is_connected(self) -> bool:
        try:
            return bool(self._pipeline is not None and self._pipeline.isRunning()
                        and not self._device.isClosed())
        except Exception:
            return False

    def __enter__(self) -> OakCamera:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @staticmethod
    def find_devices(dai: Any) -> list[Any]:
        """Every OAK visible over USB or the network; does not block (≈0.5 s on this machine)."""
        return list(dai.Device.getAllAvailableDevices())

    def connect(self) -> None:
        """Find the device, start a fixed-resolution pipeline with locked focus, exposure and
        white balance, wait for the first frame. Blocks up to ~``capture_timeout_s`` plus the
        device boot (a few seconds). Raises CameraDisconnected (no such device) or CameraFault;
        on failure everything opened is released."""
        if self.is_connected:
            return
        self.close()
        cfg = self.cfg
        if cfg.exposure_us > 1e6 / cfg.fps:
            raise CameraFault(f"exposure {cfg.exposure_us} µs does not fit a frame at {cfg.fps:g} fps",
                              hint="lower camera.exposure_us or camera.fps")
        dai = self._dai or _import_depthai()
        t0 = time.monotonic()
        infos = self.find_devices(dai)
        ids = [i.getDeviceId() for i in infos]
        if cfg.device_id:
            info = next((i for i in infos if cfg.device_id in (i.getDeviceId(), i.name)), None)
            if info is None:
                raise CameraDisconnected(
                    f"OAK {cfg.device_id} not found (searched {time.monotonic() - t0:.1f} s; found {ids or 'none'})",
                    hint="plug the camera in, or fix camera.device_id (empty takes the first one found)")
        elif not infos:
            raise CameraDisconnected(f"no OAK camera found over USB or the network "
                                     f"(searched {time.monotonic() - t0:.1f} s)",
                                     hint="plug the camera in (USB3 cable), check `lsusb | grep 03e7` "
                                          "and the udev rule for Luxonis devices")
        else:
            info = infos[0]
        self.device_id = info.getDeviceId()
        try:
            self._device = dai.Device(info)
        except RuntimeError as e:
            raise CameraDisconnected(f"cannot open OAK {self.device_id}: {e}",
                                     hint="is another program using the camera? close it, then retry") from e
        try:
            self._device.setMaxReconnectionAttempts(0)  # a lost camera must surface, not reconnect silently
            self._start_pipeline(dai)
            self._warm_up(dai)
        except BaseException:
            self.close()
            raise

    def _start_pipeline(self, dai: Any) -> None:
        cfg = self.cfg
        socket = getattr(dai.CameraBoardSocket, cfg.socket)
        calib = self._device.readCalibration()
        try:
            K, calib_w, calib_h = calib.getDefaultIntrinsics(socket)
            coeffs = calib.getDistortionCoefficients(socket)
            model = calib.getDistortionModel(socket)
            calib_lens = int(calib.getLensPosition(socket))
        except RuntimeError as e:
            raise CameraFault(f"OAK {self.device_id} has no calibration for {cfg.socket}: {e}",
                              hint="calibrate the camera (fitngp calibrate) or pick another camera.socket") from e
        self.lens_position = calib_lens if cfg.lens_position < 0 else cfg.lens_position
        if cfg.lens_position >= 0 and cfg.lens_position != calib_lens:
            log.warning("OAK %s: focus locked at %d, the calibration was made at %d: recalibrate the intrinsics",
                        self.device_id, cfg.lens_position, calib_lens)
        elif calib_lens == 0:
            log.warning("OAK %s: the calibration records lens position 0 (fixed-focus module, or none stored); "
                        "set camera.lens_position if this camera has autofocus", self.device_id)
        if "Perspective" not in str(model):
            raise CameraFault(f"the {cfg.socket} calibration uses the {model} model; only perspective lenses are "
                              "supported", hint="use a standard-FOV OAK")
        self._intrinsics = output_intrinsics(K, (calib_w, calib_h), (cfg.width, cfg.height), cfg.resize_mode,
                                             opencv_distortion(coeffs))
        resize = dai.ImgResizeMode.CROP if cfg.resize_mode == "crop" else dai.ImgResizeMode.STRETCH
        try:
            pipeline = dai.Pipeline(self._device)
            # the sensor at its calibration resolution: another sensor mode may crop differently
            cam = pipeline.create(dai.node.Camera).build(socket, sensorResolution=(calib_w, calib_h),
                                                         sensorFps=float(cfg.fps))
            lock_controls(cam.initialControl, dai, self.lens_position, cfg.exposure_us, cfg.iso, cfg.white_balance_k)
            out = cam.requestOutput((cfg.width, cfg.height), dai.ImgFrame.Type.RGB888i, resize, float(cfg.fps))
            self._queue = out.createOutputQueue(maxSize=1, blocking=False)
            self._control_queue = cam.inputControl.createInputQueue()
            pipeline.setStopOnDeviceLoss(True)
            self._pipeline = pipeline
            pipeline.start()
        except RuntimeError as e:
            raise CameraFault(f"OAK {self.device_id} refused the pipeline ({cfg.socket} at {calib_w}×{calib_h}, "
                              f"{cfg.fps:g} fps → {cfg.width}×{cfg.height}): {e}",
                              hint="check camera.socket, camera.fps and the output size") from e

    def _warm_up(self, dai: Any) -> None:
        """First frame (the pipeline runs); auto white balance converges, then is locked."""
        first = self._next_frame(dai, time.monotonic() + self.cfg.capture_timeout_s)
        try:
            t = first.getTransformation()
            if t.isValid() and tuple(t.getSize()) == (self.cfg.width, self.cfg.height):
                self.frame_intrinsics = np.asarray(t.getIntrinsicMatrix(), float)
                if self._intrinsics is not None and np.abs(self.frame_intrinsics - self._intrinsics.K).max() > 1.5:
                    log.warning("OAK %s: the frame's own intrinsics %s differ from the calibration's %s by > 1.5 px",
                                self.device_id, self.frame_intrinsics.round(2).tolist(),
                                self._intrinsics.K.round(2).tolist())
        except Exception:  # the cross-check is best effort
            pass
        if not self.cfg.white_balance_k:
            for _ in range(AWB_WARMUP_FRAMES):
                self._next_frame(dai, time.monotonic() + self.cfg.capture_timeout_s)
            ctrl = dai.CameraControl()
            ctrl.setAutoWhiteBalanceLock(True)
            self._send_control(ctrl)
        self._locked_since = time.monotonic()

    def _send_control(self, ctrl: Any) -> None:
        try:
            self._control_queue.send(ctrl)
        except Exception as e:
            raise CameraDisconnected(f"OAK {self.device_id}: cannot send camera controls: {e}") from e

    def close(self) -> None:
        """Stop the pipeline and release the device. Safe to call twice; never raises."""
        pipeline, device = self._pipeline, self._device
        self._pipeline = self._device = self._queue = self._control_queue = None
        for what, fn in (("pipeline.stop", getattr(pipeline, "stop", None)),
                         ("device.close", getattr(device, "close", None))):
            if fn is not None:
                try:
                    fn()
                except Exception as e:
                    log.warning("%s failed: %s", what, e)

    # --- use --------------------------------------------------------------------------------

    def intrinsics(self) -> Intrinsics:
        """K and distortion at the output resolution, from the device's calibration."""
        if self._intrinsics is None:
            raise CameraDisconnected("the camera is not connected", hint="connect first")
        return self._intrinsics

    def _next_frame(self, dai: Any, deadline: float) -> Any:
        queue = self._queue
        if queue is None or self._pipeline is None:
            raise CameraDisconnected("the camera is not connected", hint="connect first")
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise CameraTimeout(f"no frame from OAK {self.device_id} within {self.cfg.capture_timeout_s:g} s")
            try:
                if not self._pipeline.isRunning():
                    raise CameraDisconnected(f"the OAK {self.device_id} pipeline stopped (device lost?)")
                msg = queue.get(datetime.timedelta(seconds=min(remaining, 0.1)))
            except CameraDisconnected:
                raise
            except RuntimeError as e:  # X_LINK_ERROR and friends
                raise CameraDisconnected(f"OAK {self.device_id} lost: {e}") from e
            except Exception as e:  # MessageQueue.QueueException: the queue closed with the device
                raise CameraDisconnected(f"OAK {self.device_id} lost (frame queue closed: {e})") from e
            if msg is not None:
                return msg

    def capture(self, after: float | None = None) -> Frame:
        """The first frame whose exposure started after ``after`` (``time.monotonic()``
        seconds; default: now). Blocks up to ``capture_timeout_s``; raises CameraTimeout or
        CameraDisconnected. ``Frame.timestamp`` is the exposure start on the same clock."""
        dai = self._dai or _import_depthai()
        t_after = max(time.monotonic() if after is None else after, self._locked_since)
        deadline = time.monotonic() + self.cfg.capture_timeout_s
        skipped = 0
        while True:
            msg = self._next_frame(dai, deadline)
            start = msg.getTimestamp(dai.CameraExposureOffset.START).total_seconds()
            if start >= t_after:
                break
            skipped += 1
        bgr = msg.getCvFrame()
        if bgr.shape[:2] != (self.cfg.height, self.cfg.width):
            raise CameraFault(f"OAK {self.device_id} sent {bgr.shape[1]}×{bgr.shape[0]}, expected "
                              f"{self.cfg.width}×{self.cfg.height}")
        return Frame(image=np.ascontiguousarray(bgr[..., ::-1]), timestamp=start,
                     exposure_us=msg.getExposureTime().total_seconds() * 1e6,
                     info={"sequence": msg.getSequenceNum(), "lens_position": msg.getLensPosition(),
                           "iso": msg.getSensitivity(), "skipped_frames": skipped, "device_id": self.device_id})
