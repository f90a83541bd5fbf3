# The default simulated cell: a UR5e with a wrist camera over a table of M8 parts.
# Every key is optional; `fitngp config --show` prints all of them with their defaults.
cell:
  name: sim-cell
  runs_dir: runs
arm:
  driver: sim
camera:
  driver: sim
  width: 640
  height: 480
sim:
  scene: default
scan:
  radius: 0.30
objects:
  catalogue: config/objects/m8.yaml
