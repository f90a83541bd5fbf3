# Qualitative scene: thin reflective washers, a box (lying flat) and a food can (standing) beside
# M8 bolts and a nut: objects of very different sizes in one scene, as in the paper.
name: mixed
centre: [0.45, 0.0]
radius: 0.09
seed: 21
objects:
  - model: box
    rest: 0
  - model: can
    rest: 0
random: {m8_washer: 3, m8x25_hex_bolt: 1, m8x30_hex_bolt: 1, m8_nut: 1}
