# Thin Cardboard as the simulator had it before it was made a 2 mm sheet of Cardboard's material
# (docs/findings.md): its layer 10x stiffer in contact than a 2 mm layer of Cardboard's material
# (timeconst 0.03 s against 0.095 s, depth 1.0 mm against 1.6). For the before/after figures:
#   ttnpb recognize --study --surfaces docs/findings/thin_cardboard_before.yaml,thin_cardboard ...
name: thin_cardboard_before
friction: 0.32
timeconst: 0.03
compliant_depth: 1.0
thickness: 2.0
texture_amplitude: 0.2
texture_wavelength: 7.2
base: foam
base_transmission: 0.6
