"""Names vulture cannot see used (`make test` runs vulture over fitngp/, tests/ and bench/ with this
file). Each is used by a framework, a file format, a wire protocol or a reader outside Python."""

# ruff: noqa
# mypy: ignore-errors
from fitngp.calibration.validate import PoseErrorStats

# the CLI's handler table names them as "module:function" strings (fitngp/cli/__init__.py)
cmd_bench, cmd_calibrate, cmd_config, cmd_field, cmd_fit, cmd_run, cmd_sim

# dataclass fields written into reports and JSON (read by people and by json consumers)
PoseErrorStats.rms_mm, PoseErrorStats.rms_deg
normal_band  # fitting/fitness.py Bands: kept beside the band offsets it describes
mask_pixels  # fitting/proposals.py Proposal: the view segmentation's pixel count
active  # cell/drivers.py SimGripper: the simulated gripper's activation state, as the real one has

# attributes set on OpenCV / ruckig / Textual objects, read by those libraries
tryRefineMarkers, cornerRefinementMethod  # cv2.aruco.RefineParameters / DetectorParameters
current_position, current_velocity, current_acceleration  # ruckig.InputParameter
target_position, target_velocity, target_acceleration, duration_discretization
can_focus  # textual widgets
DEFAULT_CSS, CSS_PATH, TITLE, ENABLE_COMMAND_PALETTE  # textual App / Widget class attributes
get_default_screen  # textual App hook
COMMAND_PALETTE_DISPLAY, COMMANDS  # textual App: the command palette's key and providers
discover  # textual command Provider hook (the palette's list before typing)
forward  # torch.nn.Module.forward, called through __call__

# register and command codes of the Robotiq Modbus map and the RTDE wire protocol, kept complete
GSTA_ACTIVATING, GSTA_RESET, GOBJ_AT_POSITION, going, current_ma
CMD_GET_STEPTIME, CMD_SERVO_STOP, CMD_SET_PAYLOAD, CMD_IS_JOINTS_WITHIN_SAFETY_LIMITS, CMD_SET_TCP

# sim config fault switches (sim.faults.*), read by name (getattr) in sim/arm.py and cell/pipeline.py
protective_stop_at_view, disconnect_at_view, stall_at_view
checkpoint_error_at_step, device_lost_at_step, fit_device_lost_at

# render constants kept beside their siblings (METAL_SHININESS is used)
MATTE_SHININESS

# the Segmenter protocol: what MaskFileSegmenter and any other view segmenter implement
Segmenter

# names of unused parts of tuples and context-manager arguments
kt, exc
