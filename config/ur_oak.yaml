# A real cell: a UR5e (e-Series) through ur_rtde, an OAK colour camera on its wrist through
# depthai, and a Robotiq 2F-85 on a USB-RS485 adapter. Copy this file and edit the marked values.
# Before the first run: robot in REMOTE control mode (pendant, top right), speed slider at 100 %,
# the safety configuration's joint limits and planes set on the pendant.
# `fitngp config --show --config config/ur_oak.yaml` prints every key with its meaning.
cell:
  name: ur5e-oak-cell
  runs_dir: runs
arm:
  driver: ur
  model: ur5e
  host: 192.168.1.10            # EDIT: the controller's address
  connect_timeout_s: 2.0        # each pre-flight step (RTDE handshake, script and dashboard ports)
  stale_after_s: 0.1            # 50 controller steps at 500 Hz without a new timestamp = stale
  frequency_hz: 500             # 125 for a CB3
  tcp_offset: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]   # the flange is the TCP; the hand-eye holds the camera
  payload_kg: 1.25              # EDIT: the whole tool: 2F-85 (0.925 kg) + camera + mount; refused below the gripper alone
  payload_cog: [0.0, 0.0, 0.055] # EDIT: the tool's centre of gravity from the flange, m (the pendant's payload estimation can measure both)
  servo_lookahead_s: 0.1
  servo_gain: 300
  following_error_rad: 0.05     # a move stops when the arm is not following its setpoints
  isolate_process: true         # ur_rtde in a child process: it cannot freeze or crash the app
camera:
  driver: oak
  device_id: ""                 # EDIT: the MXID (or IP) to pin one camera; empty takes the first found
  socket: CAM_A
  width: 640
  height: 480
  fps: 15
  resize_mode: crop             # the intrinsics follow the same resize
  exposure_us: 8000             # EDIT for your light: locked for the whole scan
  iso: 400
  white_balance_k: 0            # 0: auto for a moment at connect, then locked
  capture_timeout_s: 2.0
  hand_eye_file: current        # the last `fitngp calibrate` (until then the nominal tcp_T_cam, with a warning)
gripper:
  driver: robotiq
  model: 2f85
  port: /dev/ttyUSB0            # EDIT: the USB-RS485 adapter (a udev symlink is steadier), or on the wrist of an
                                # e-Series arm: socket://192.168.1.10:54321 (tool communication interface forwarded
                                # to TCP), or driver: robotiq_urcap with urcap_host: 192.168.1.10 (the Robotiq URCap)
  baudrate: 115200
  slave_id: 9
  timeout_s: 0.5
  open_before_scan: true
scan:
  radius: 0.30
objects:
  catalogue: config/objects/m8.yaml
