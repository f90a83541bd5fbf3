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
  # the default penalties: the field starts transparent (field.density_init), so free space is
  # clear without the 10x opacity penalty that also removed the parts (docs/bench/realistic/README.md)
  appearance: true               # each image's exposure and white balance vary
  per_frame_lr_scale: 1.0        # a real arm: every view has its own pose error
  lr_pose_translation: 1.0e-4
  lr_pose_rotation: 5.0e-4
  pose_accumulate: 8
  pose_start: 0.1
  pose_align_at: [0.25, 0.5, 0.75]
  rollback_psnr_drop: 1.0
objects:
  catalogue: config/realistic/catalogue.yaml
