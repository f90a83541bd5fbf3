# fault_tiny.yaml on a 5 mm grid over a wider box: the 40-step field then holds one cluster solid
# enough for a local field (the suite's "local fields" stage); ~2× the field's time.
extends: fault_tiny.yaml
field:
  half_extent_xy: 0.1
  voxel_schedule: [0.005]
fit:
  proposal_occupancy: 0.3
  min_cluster_mm3: 150
