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
  # measured on `fitngp bench realistic --quick` (docs/field.md, docs/bench/realistic/README.md):
  # with the baseline's settings r1's field stayed 80% occupied at 91 samples a ray; with these
  # it clears to 7% at 2.8 samples a ray (19k rays/s instead of 3.8k)
  lambda_sparsity: 0.01          # 10x the default: free space clears in ~100 steps on these renders
  lambda_entropy: 0.003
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
