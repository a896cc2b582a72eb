# A user surface: a 3 mm rubber mat on the desk. Grippier than any trained surface (friction 1.3 against
# the tape-wrapped skin), softer than Desk, harder than Foam, flat. Fields: ttnpb.sim.materials.SurfaceSpec.
name: rubber_mat
friction: 1.3
timeconst: 0.04
compliant_depth: 1.5
thickness: 3.0
