# A user surface: a 4 mm cork board on the desk. Moderate friction, between Desk and Cardboard in
# softness, a fine grain (small ridges). Fields: ttnpb.sim.materials.SurfaceSpec.
name: cork_board
friction: 0.5
timeconst: 0.02
compliant_depth: 1.0
thickness: 4.0
texture_amplitude: 0.1
texture_wavelength: 3.0
