# The fault suite's step-budget cell with one rescan round of at most 3 views (tests/test_rescan.py):
# its field fits noise, so every object is unsure and the round always runs.
extends: fault_tiny.yaml
rescan:
  rounds: 1
  max_views: 3
  confidence_threshold: 1.0
  azimuths: 6
  radii_m: [0.3]
  region_min_views: 0
fit:
  coverage_max_mm_per_px: 20.0   # 48×36 images: a pixel spans ~6 mm at 0.3 m
