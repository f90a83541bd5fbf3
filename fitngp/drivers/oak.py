"""Luxonis OAK camera through depthai 3 (the v3 ``Camera`` node).

What this driver does, and why (HARDWARE.md, checked on depthai 3.12):

* Finding a device never blocks: ``dai.Device.getAllConnectedDevices()`` lists USB and network
  devices in well under a second, while ``dai.Device()`` / ``dai.Pipeline()`` with no device
  raise only after ~11 s. A missing or busy device is a :class:`CameraDisconnected` that says
  what was found.
* Fixed geometry: the sensor runs at the resolution its calibration was made at
  (``getDefaultIntrinsics``), pinned with ``build(socket, sensorResolution=...)`` so that the
  node cannot pick a differently cropped sensor mode. depthai refuses a ``sensorResolution``
  that is not exactly one of the sensor's modes (``getConnectedCameraFeatures()[i].configs``),
  and a calibration is often stored at a size that is not one (e.g. 1920×1080 on a 4056×3040
  sensor), so :func:`pick_sensor_mode` takes the nearest mode of the same aspect ratio (a pure
  scale of the calibrated frame, so K carries over) and the driver logs which; a sensor with no
  such mode is refused with its list. The output is ``width``×``height``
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
* Busy is not missing: a camera another program has booted is absent from
  ``getAllAvailableDevices()`` but listed by ``getAllConnectedDevices()`` as booted, and is
  reported as busy. After :meth:`OakCamera.close` the camera reboots and re-enumerates (a couple
  of seconds over USB, longer over PoE), so the next ``connect()`` waits up to
  ``reenumerate_timeout_s`` for it instead of calling it unplugged.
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

BOOTED_STATES = {"X_LINK_BOOTED", "X_LINK_FLASH_BOOTED", "X_LINK_BOOTED_NON_EXCLUSIVE", "X_LINK_GATE_BOOTED"}
"""XLinkDeviceState names of a device some program has booted (opened)."""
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


def pick_sensor_mode(modes: list[tuple[int, int, float, float]], calib_size: tuple[int, int],
                     fps: float) -> tuple[int, int]:
    """The sensor mode ``(w, h)`` to run for a calibration made at ``calib_size``.

    ``modes``: the sensor's own ``(width, height, min_fps, max_fps)``. The calibration's size if
    it is a mode; else the nearest mode (by area) of the same aspect ratio that runs at ``fps``:
    the same field of view scaled, so the calibration's K carries over. Raises CameraFault listing
    the modes when none has that aspect ratio (another one would crop the field of view).
    """
    W, H = calib_size
    usable = [(w, h) for w, h, lo, hi in modes if lo - 1e-6 <= fps <= hi + 1e-6] or [(w, h) for w, h, *_ in modes]
    if (W, H) in usable:
        return (W, H)
    same = [(w, h) for w, h in usable if abs(w / h - W / H) < 0.01 * W / H]
    if not same:
        listed = ", ".join(f"{w}×{h} ({lo:g}–{hi:g} fps)" for w, h, lo, hi in modes)
        raise CameraFault(f"the calibration was made at {W}×{H}, and no mode of this sensor has that aspect ratio "
                          f"(its modes: {listed})",
                          hint="recalibrate the camera's intrinsics at one of those modes")
    return min(same, key=lambda m: (abs(np.log(m[0] * m[1] / (W * H))), -m[0]))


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
        self.sensor_mode: tuple[int, int] | None = None
        """The sensor resolution the pipeline runs (one of the sensor's own modes)."""
        self._closed_at: float | None = None  # when this driver last closed the device (it re-enumerates)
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
    def find_devices(dai: Any) -> tuple[list[Any], list[Any]]:
        """(available, booted): every OAK visible over USB or the network, split into those that
        can be opened and those another program has booted (``getAllAvailableDevices`` leaves the
        latter out). One search, ≈0.5 s here; does not block."""
        infos = list(dai.Device.getAllConnectedDevices())
        booted = [i for i in infos if str(getattr(i, "state", "")).split(".")[-1] in BOOTED_STATES]
        return [i for i in infos if i not in booted], booted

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
        info = self._find(dai)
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

    def _matches(self, info: Any) -> bool:
        return not self.cfg.device_id or self.cfg.device_id in (info.getDeviceId(), info.name)

    def _find(self, dai: Any) -> Any:
        """The device to open. Right after this driver closed it, wait up to
        ``reenumerate_timeout_s`` while it reboots; otherwise answer at once. Raises
        CameraDisconnected: busy (booted by another program) or not found."""
        cfg = self.cfg
        t0 = time.monotonic()
        wait = self._closed_at is not None and t0 - self._closed_at < cfg.reenumerate_timeout_s
        deadline = (self._closed_at or t0) + cfg.reenumerate_timeout_s if wait else t0
        while True:
            infos, booted = self.find_devices(dai)
            info = next((i for i in infos if self._matches(i)), None)
            if info is not None:
                if wait and time.monotonic() - t0 > 0.1:
                    log.info("OAK %s re-enumerated %.1f s after close", info.getDeviceId(), time.monotonic() - t0)
                return info
            if time.monotonic() >= deadline:
                break
            time.sleep(0.1)
        searched = time.monotonic() - t0
        booted = [i for i in booted if self._matches(i)]
        if booted:
            raise CameraDisconnected(
                f"OAK {booted[0].getDeviceId()} is busy: opened by another program",
                hint="close the other program that uses it (another fitngp, a depthai viewer or script), then retry")
        ids = [i.getDeviceId() for i in infos]
        if wait:
            raise CameraDisconnected(
                f"OAK {cfg.device_id or self.device_id} did not re-enumerate within {cfg.reenumerate_timeout_s:g} s "
                f"of close (found {ids or 'none'})",
                hint="a PoE camera can take longer: raise camera.reenumerate_timeout_s; else check its cable")
        if cfg.device_id:
            raise CameraDisconnected(
                f"OAK {cfg.device_id} not found (searched {searched:.1f} s; found {ids or 'none'})",
                hint="plug the camera in, or fix camera.device_id (empty takes the first one found); if another "
                     "program just closed it, it re-enumerates for a few seconds: retry")
        raise CameraDisconnected(f"no OAK camera found over USB or the network (searched {searched:.1f} s)",
                                 hint="plug the camera in (USB3 cable), check `lsusb | grep 03e7` "
                                      "and the udev rule for Luxonis devices")

    def _sensor_modes(self, socket: Any) -> list[tuple[int, int, float, float]]:
        """The sensor's own modes on ``socket``: (width, height, min fps, max fps)."""
        features = list(self._device.getConnectedCameraFeatures())
        feature = next((f for f in features if f.socket == socket), None)
        if feature is None:
            raise CameraFault(f"OAK {self.device_id} has no camera on {self.cfg.socket} "
                              f"(it has {[str(f.socket).split('.')[-1] for f in features]})",
                              hint="set camera.socket to one of those")
        return [(int(c.width), int(c.height), float(c.minFps), float(c.maxFps)) for c in feature.configs]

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
        modes = self._sensor_modes(socket)
        sensor = pick_sensor_mode(modes, (calib_w, calib_h), float(cfg.fps)) if modes else (calib_w, calib_h)
        self.sensor_mode = sensor
        if sensor != (calib_w, calib_h):
            log.info("OAK %s: sensor mode %d×%d (the calibration's %d×%d is not one of its modes; same aspect "
                     "ratio, so its intrinsics carry over)", self.device_id, *sensor, calib_w, calib_h)
        try:
            pipeline = dai.Pipeline(self._device)
            # the sensor at its calibration resolution: another sensor mode may crop differently
            cam = pipeline.create(dai.node.Camera).build(socket, sensorResolution=sensor,
                                                         sensorFps=float(cfg.fps))
            lock_controls(cam.initialControl, dai, self.lens_position, cfg.exposure_us, cfg.iso, cfg.white_balance_k)
            out = cam.requestOutput((cfg.width, cfg.height), dai.ImgFrame.Type.RGB888i, resize, float(cfg.fps))
            self._queue = out.createOutputQueue(maxSize=1, blocking=False)
            self._control_queue = cam.inputControl.createInputQueue()
            pipeline.setStopOnDeviceLoss(True)
            self._pipeline = pipeline
            pipeline.start()
        except RuntimeError as e:
            raise CameraFault(f"OAK {self.device_id} refused the pipeline ({cfg.socket} at {sensor[0]}×{sensor[1]}, "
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
        if device is not None:
            self._closed_at = time.monotonic()  # it reboots and re-enumerates now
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
