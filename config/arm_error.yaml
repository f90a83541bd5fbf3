# The default scene on a cell with a real arm's camera-pose error (about 1.5 mm / 0.4 deg RMS per
# view after the nominal hand-eye, part common to every view, part random per view) and the
# per-frame pose refinement that corrects it. `bench/pose_job.py` runs the same job on these
# images twice, with the poses the cell believes and with the TRUE poses, and compares the
# objects' errors (docs/field.md, "Camera poses from an arm's error").
extends: sim.yaml
sim:
  errors:
    hand_eye_translation_mm: 0.9
    hand_eye_rotation_deg: 0.32
  arm_errors:
    enabled: true
field:
  threads: 1
  step_threads: 2
  per_frame_lr_scale: 1.0        # every view has its own pose error
  lr_pose_translation: 1.0e-4
  lr_pose_rotation: 5.0e-4
  pose_accumulate: 8
  pose_start: 0.1
  # four alignment rounds of 200 iterations x 128 rays a frame: 0.27 mm / 0.029 deg from this
  # error on one scan (docs/field.md)
  pose_align_at: [0.25, 0.5, 0.75, 0.84]
  pose_align_iterations: 200
  pose_align_rays: 128
  rollback_psnr_drop: 1.0
