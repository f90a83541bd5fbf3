# Qualitative scene: thin reflective washers, a box and a food can beside M8 bolts and a nut.
name: mixed
centre: [0.45, 0.0]
radius: 0.09
seed: 21
random: {box: 1, can: 1, m8_washer: 3, m8x25_hex_bolt: 1, m8x30_hex_bolt: 1, m8_nut: 1}
