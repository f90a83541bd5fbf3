# The fault suite's step-budget cell (tests/test_fault_suite.py): 6 views at 48×36, a 40-step
# field on an 8 mm grid and an 8-hypothesis fit without polish or spin, so that a job takes
# ~20 s on two shared cores. The field is far too coarse to find the parts (it fits noise): the
# suite compares a resumed job with a clean one, not with the truth, so the gates are off.
extends: ../../config/sim.yaml
camera: {width: 48, height: 36}
scan: {views: 6, min_views: 4, seed: 1}
field:
  max_steps: 40
  half_extent_xy: 0.08
  height: 0.04
  local_fields: true
  local_steps: 4
  max_local_fields: 1
  max_local_box: 1.0
  local_voxel: 0.004
  batch_rays: 256
  budget_s: 600
  voxel_schedule: [0.008]
  schedule_at: [0.0]
  eval_every_steps: 10
  warmup_steps: 8
  # a field this short does not grow its parts from the default transparent start: start in fog
  density_init: -4.0
  lr_density: 0.2
  lambda_sparsity: 0.01
  occupancy_every: 8
  downscale: 1
  gate_min_psnr_db: 0
  gate_min_step_fraction: 0
  gate_max_occupied: 1
fit:
  hypotheses: 8
  iterations: 20
  surface_points: 64
  coarse_points: [32, 64]
  polish_iterations: 0
  spin_refine: false
  spin_views: false
  overlay_views: 1
  proposal_occupancy: 0.05
  proposal_voxel_m: 0.002
  min_fitness: 0.0
  gate_min_objects: 0
