# A seconds-sized job for the tests of `fitngp bench speed` and bench/gpu_check.sh: the default
# simulated cell at 160×120 with 12 of its views, a 60-step field and a short fit (the numbers
# mean nothing; the machinery is the real job's).
extends: ../../config/sim.yaml
camera:
  width: 160
  height: 120
scan:
  views: 12
  min_views: 8
field:
  max_steps: 60
  local_steps: 4
  warmup_steps: 8
  # a field this short does not grow its parts from the default transparent start: start in fog
  density_init: -4.0
  occupancy_every: 8
  downscale: 1
  batch_rays: 2048
  lr_density: 0.4
  max_local_fields: 2
  budget_s: 1200
  threads: 1
  eval_every_steps: 10
fit:
  hypotheses: 24
  iterations: 30
  polish_iterations: 5
  spin_views_max: 4
  overlay_views: 1
  min_fitness: 0.05
