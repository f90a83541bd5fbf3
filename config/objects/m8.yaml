# The M8 parts of the paper's quantitative scenes (Fit-NGP, Taher et al.): meshes in mm, model
# frame as in docs/dev/CONTRACTS.md (symmetry axis z, origin at the bounding-box centre).
# count: the expected number of instances, or "any".
objects:
  - name: m8_nut
    mesh: ../meshes/m8_nut.ply
    units: mm
    symmetry: dihedral:6
    count: any
  - name: m8x25_hex_bolt
    mesh: ../meshes/m8x25_hex_bolt.ply
    units: mm
    symmetry: cyclic:6
    count: any
  - name: m8x30_hex_bolt
    mesh: ../meshes/m8x30_hex_bolt.ply
    units: mm
    symmetry: cyclic:6
    count: any
  - name: m8x25_socket_screw
    mesh: ../meshes/m8x25_socket_screw.ply
    units: mm
    symmetry: cyclic:6
    count: any
