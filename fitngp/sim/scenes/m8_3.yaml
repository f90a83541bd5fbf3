# The paper's quantitative set, scene 3 of 4 (43 instances in all: M8 nuts, M8x25 and M8x30 hex
# bolts, M8x25 socket screws) at random stable, non-overlapping resting poses.
name: m8_3
centre: [0.45, 0.0]
radius: 0.065
seed: 103
random: {m8_nut: 3, m8x25_hex_bolt: 2, m8x30_hex_bolt: 3, m8x25_socket_screw: 3}
