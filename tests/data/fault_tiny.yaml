# The fault suite's step-budget cell (tests/test_fault_suite.py): few views, small images, a few
# training steps and one or two tiny local fields, so each job takes seconds on two shared cores.
extends: ../../config/sim.yaml
camera: {width: 64, height: 48}
scan: {views: 8, min_views: 4, seed: 1}
field:
  max_steps: 30
  local_fields: true
  local_steps: 6
  max_local_fields: 2
  local_voxel: 0.002
  batch_rays: 256
  budget_s: 600
  voxel_schedule: [0.008]
  schedule_at: [0.0]
  eval_every_steps: 10
  warmup_steps: 4
  gate_min_psnr_db: 0
  gate_min_step_fraction: 0
  gate_max_occupied: 1
fit: {hypotheses: 8, iterations: 10, surface_points: 128, gate_min_objects: 0, overlay_views: 1}
