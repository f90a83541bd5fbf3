# The README's demo: the default simulated cell after its integrator calibrated it.
# `make demo` first runs `fitngp calibrate --headless --sim --out runs/calibration` (about 10 s),
# which writes the hand-eye this file points at, then the whole job with it.
extends: sim.yaml
camera:
  hand_eye_file: runs/calibration/hand_eye.yaml
field:
  # one torch thread: on these shared 2-core machines a second thread made the field's small
  # elementwise ops slower (13.7 ms vs 29 ms measured, docs/field.md)
  threads: 1
