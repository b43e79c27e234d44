# 2000 scenarios from the preset's training distribution (n ~ UniformInt[4, 20], v_b ~ U[2, 9]).
name: train_dist
description: 2000 draws from the training distribution
preset: paper
seed: 200000                  # scenario i has seed 200000 + i
scenarios_per_cell: 2000
spacing: null
n: null
v_b: null
