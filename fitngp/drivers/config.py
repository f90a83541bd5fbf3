"""Driver configs: one frozen dataclass per driver, each field documented under it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from fitngp.options import option

# UR5e joint limits and safe default motion limits (rad, rad/s, rad/s², rad/s³).
UR5E_JOINT_LIMITS = (6.2832, 6.2832, 3.1416, 6.2832, 6.2832, 6.2832)


@dataclass(frozen=True)
class ArmConfig:
    """The robot arm."""

    driver: Literal["sim", "ur"] = option("sim", "which Arm implementation: 'sim' (simulated UR5e) or 'ur' (ur_rtde)")
    model: Literal["ur5e"] = option("ur5e", "kinematic model (DH table) of the arm")
    host: str = option("192.168.1.10", "robot controller address (ur driver)")
    connect_timeout_s: float = option(2.0, "seconds to probe the RTDE port before connecting", gt=0, le=60)
    stale_after_s: float = option(0.1, "receive data older than this is a stale-connection fault", gt=0, le=5)
    frequency_hz: float = option(500.0, "RTDE control/receive frequency (500 Hz e-Series, 125 Hz CB3)",
                                 gt=0, le=500)
    joint_lower: tuple[float, float, float, float, float, float] = option(
        (-6.2832, -6.2832, -3.1416, -6.2832, -6.2832, -6.2832), "lower joint limits, rad")
    joint_upper: tuple[float, float, float, float, float, float] = option(
        UR5E_JOINT_LIMITS, "upper joint limits, rad")
    # Defaults for a stop-and-capture scan with a ~0.3 kg camera: under half the UR5e's 180°/s joint
    # speed, 4 rad/s² (ur_rtde allows 40), jerk ramps of 0.1 s so the camera does not ring before the
    # settle ends. The 78-view scan takes 56.5 s at the arm with these, 69.5 s at 1/2/20 (bench/scan_time.py).
    max_velocity: float = option(1.5, "joint speed limit for planned motion, rad/s", gt=0, le=3.14)
    max_acceleration: float = option(4.0, "joint acceleration limit, rad/s²", gt=0, le=40)
    max_jerk: float = option(40.0, "joint jerk limit, rad/s³", gt=0, le=2000)
    home: tuple[float, float, float, float, float, float] = option(
        (2.8771, -1.5027, 1.8866, -1.9548, -1.5708, 2.8771),
        "joint configuration the cell starts from, rad (default: elbow up in front of the arm, the camera "
        "0.3 m above the scan centre (0.45, 0, 0) looking down; every scan's IK chain starts here)")
    tcp_offset: tuple[float, float, float, float, float, float] = option(
        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0), "TCP offset set on the controller [x y z rx ry rz], m and axis-angle")
    payload_kg: float = option(0.3, "mass of the whole tool on the flange (camera + mount + gripper), kg; "
                               "the ur driver's setPayload overrides the pendant's", ge=0, le=5)
    payload_cog: tuple[float, float, float] = option(
        (0.0, 0.0, 0.03), "the whole tool's centre of gravity from the flange [x y z], m (ur driver)")
    dashboard_port: int = option(29999, "dashboard server port (ur driver)", ge=1, le=65535)
    servo_lookahead_s: float = option(0.1, "servoJ lookahead time: smooths tracking, adds lag, s (ur driver)",
                                      ge=0.03, le=0.2)
    servo_gain: float = option(300.0, "servoJ proportional gain (ur driver)", ge=100, le=2000)
    start_tolerance_rad: float = option(0.01, "a trajectory may start at most this far from the measured joints, rad",
                                        gt=0, le=0.2)
    goal_tolerance_rad: float = option(0.002, "a move is done when every joint is this close to the goal, rad",
                                       gt=0, le=0.05)
    settle_timeout_s: float = option(2.0, "after the last sample, the arm must reach the goal within this, s",
                                     gt=0, le=30)
    following_error_rad: float = option(
        0.05, "during a move the arm must stay this close to a setpoint of the last 2 lookahead times, rad",
        gt=0, le=0.5)
    upper_range_registers: bool = option(
        False, "ur_rtde uses RTDE registers 24–47 instead of 0–23, for a controller whose fieldbus adapter "
               "(EtherNet/IP, PROFINET, MODBUS) holds the lower ones (ur driver)")
    isolate_process: bool = option(
        True, "run ur_rtde in a child process: its constructors hold the GIL and it can crash on a dropped "
              "connection; neither may freeze or kill the app (ur driver)")

    def check(self) -> None:
        for i, (lo, hi) in enumerate(zip(self.joint_lower, self.joint_upper)):
            if lo >= hi:
                raise ValueError(f"joint_lower: joint {i}: lower limit {lo} must be below upper {hi}")


@dataclass(frozen=True)
class CameraConfig:
    """The wrist camera."""

    driver: Literal["sim", "oak"] = option("sim", "which Camera implementation: 'sim' or 'oak' (depthai)")
    device_id: str = option("", "OAK device id (MXID) or empty for the first device found")
    width: int = option(640, "image width, px", ge=16, le=8192)
    height: int = option(480, "image height, px", ge=16, le=8192)
    exposure_us: int = option(8000, "locked exposure time for a scan, µs", ge=1, le=33000)
    iso: int = option(400, "locked sensor sensitivity", ge=100, le=1600)
    capture_timeout_s: float = option(2.0, "a capture that takes longer is a CameraTimeout", gt=0, le=60)
    socket: Literal["CAM_A", "CAM_B", "CAM_C", "CAM_D"] = option("CAM_A", "OAK camera socket (CAM_A: colour)")
    fps: float = option(15.0, "sensor frame rate; the exposure must fit one frame", gt=0, le=60)
    resize_mode: Literal["crop", "stretch"] = option(
        "crop", "how the sensor image becomes width×height (the intrinsics follow the same resize)")
    white_balance_k: int = option(0, "manual white balance, K (1000..12000); 0: auto for a moment, then locked",
                                  ge=0, le=12000)
    lens_position: int = option(-1, "manual focus 0..255; -1: the calibration's lens position (keeps K valid)",
                                ge=-1, le=255)
    tcp_T_cam: tuple[float, float, float, float, float, float, float] = option(
        (0.0, -0.06, 0.04, 0.0, 0.0, 0.0, 1.0),
        "nominal hand-eye: camera pose in the TCP frame [x y z qx qy qz qw], m (replaced by calibration)")
    reenumerate_timeout_s: float = option(
        10.0, "after close() an OAK reboots and re-enumerates (USB: a few s, PoE: longer): the next connect waits "
              "this long for it, s", ge=0, le=120)
    hand_eye_file: str = option("current", "calibrated hand-eye YAML; 'current': the cell's current calibration "
                                "(calibration.current, written by fitngp calibrate); empty: the nominal tcp_T_cam")


# The gripper's own mass (Robotiq 2F-85 / 2F-140 instruction manual, specifications), which the
# arm's payload must include: a payload set too low makes the controller's model wrong (protective
# stops, following errors), and setPayload overrides what the pendant says.
GRIPPER_MASS_KG = {"2f85": 0.925, "2f140": 1.025}


@dataclass(frozen=True)
class GripperConfig:
    """The gripper (optional)."""

    driver: Literal["none", "sim", "robotiq", "robotiq_urcap"] = option(
        "none", "gripper implementation: 'robotiq' (Modbus RTU on `port`), 'robotiq_urcap' (the Robotiq URCap's "
                "socket on the controller, `urcap_host`), 'sim', or 'none'")
    port: str = option("/dev/ttyUSB0", "Modbus RTU port (robotiq driver): a serial device (a USB-RS485 adapter, "
                       "e.g. /dev/ttyUSB0) or a pyserial URL, e.g. socket://192.168.1.10:54321 for an e-Series "
                       "arm's tool communication interface forwarded to a TCP port")
    baudrate: int = option(115200, "serial baud rate", choices=(9600, 19200, 38400, 57600, 115200))
    slave_id: int = option(9, "Modbus slave id (Robotiq default 9)", ge=1, le=247)
    urcap_host: str = option("", "controller address where the Robotiq Grippers URCap listens (robotiq_urcap "
                             "driver; usually arm.host)")
    urcap_port: int = option(63352, "the Robotiq URCap's socket port (robotiq_urcap driver)", ge=1, le=65535)
    timeout_s: float = option(0.5, "read/write timeout, s", gt=0, le=10)
    keepalive_s: float = option(0.25, "read the status when idle this long, s: the gripper faults (0x09) after 1 s "
                                "without a request; 0: off", ge=0, le=0.8)
    open_before_scan: bool = option(True, "open the fingers before a scan so they stay out of view")
    model: Literal["2f85", "2f140"] = option("2f85", "Robotiq model: sets the stroke (85 or 140 mm) and the mass "
                                             "the arm's payload must include")
    activation_timeout_s: float = option(10.0, "activation (fingers open and close once) must finish within, s",
                                         gt=0, le=60)
    move_timeout_s: float = option(5.0, "a move must stop (at position or on an object) within, s", gt=0, le=60)
    default_force: float = option(0.5, "force for open(), 0…1", ge=0, le=1)

    def check(self) -> None:
        if self.driver == "robotiq_urcap" and not self.urcap_host.strip():
            raise ValueError("urcap_host: the robotiq_urcap driver needs the controller's address "
                             "(usually the same as arm.host)")
