# The default simulated scene: five M8 parts around the scan centre, within a 12 cm circle.
name: default
centre: [0.45, 0.0]
radius: 0.05
seed: 11
random: {m8_nut: 2, m8x25_hex_bolt: 1, m8x30_hex_bolt: 1, m8x25_socket_screw: 1}
