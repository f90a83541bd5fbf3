# The realistic suite's cell (`fitngp bench realistic`): the default simulated cell with a real
# arm's pose error, the physically based renderer, the lens distortion of a small wrist camera.
# The default cell (config/sim.yaml) and the M8 protocol keep their numbers: nothing here is on there.
extends: ../sim.yaml
camera:
  width: 640
  height: 480
sim:
  errors:
    # with the arm's errors below, the camera poses the cell believes (nominal FK · nominal
    # hand-eye) are ~1.5 mm / 0.4° RMS off the truth (docs/sim.md)
    hand_eye_translation_mm: 0.9
    hand_eye_rotation_deg: 0.32
  arm_errors:
    enabled: true
  render:
    engine: pbr
    distortion: [-0.08, 0.03, 0.0004, -0.0003, 0.0]
field:
  threads: 1
objects:
  catalogue: config/realistic/catalogue.yaml
