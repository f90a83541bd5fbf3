# The README's demo: the default simulated cell after its integrator calibrated it.
# `make demo` first runs `fitngp calibrate --headless --sim --out runs/calibration` (about 10 s),
# which writes the hand-eye this file points at, then the whole job with it.
extends: sim.yaml
camera:
  hand_eye_file: runs/calibration/hand_eye.yaml
field:
  # one torch thread: beside a busy core, two made the field 1.7x slower (docs/field.md)
  threads: 1
  # the second core through Python threads instead: each global step's batch in two parts at
  # once (no slower beside a busy core), and the local fields two at a time (field.local_workers)
  step_threads: 2
