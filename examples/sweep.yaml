# A sweep for `ttnpb sweep examples/sweep.yaml --out runs/sweep --workers 2` (or --ray HEAD:6379).
# Paths are relative to this file; on a cluster they must be readable on every node (shared storage).
dataset: ../runs/demo/replica0/data/train.h5   # a make demo's replica 0
objective: e_ave          # nn_same_surface, silhouette, ttnpb_1step, ttnpb_4step or e_ave
mode: min                 # min or max
samples: 1                # repeats of the grid (random draws for uniform / loguniform)
train:                    # the base TrainConfig of every trial (one torch thread each)
  epochs: 200
  summary_weight: 1.0
search:                   # grid: every value; choice: one drawn; uniform / loguniform: [low, high]
  train.pb_lr: {grid: [0.001, 0.003, 0.01]}
  train.summary_weight: {grid: [0.0, 1.0]}
  planner.gamma_max: {grid: [0.05, 0.1]}
  task.smoothing_weight: {choice: [0.1, 1.0]}
control:                  # the run whose E_ave is the objective
  surface: foam
  task: 2
  controller: correct
  steps: 100
  seed: 0
