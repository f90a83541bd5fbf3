# The default simulated cell with the nominal (uncalibrated) hand-eye, 2 mm / 0.5° off the true
# one, and one torch thread for the field (as config/demo.yaml): the paper's uncalibrated
# comparison for `fitngp bench paper --config config/nominal_1thread.yaml` (docs/bench/).
extends: sim.yaml
field:
  threads: 1
