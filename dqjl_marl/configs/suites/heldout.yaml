# The fixed held-out set of a training run's final evaluation: 500 training-distribution draws
# with seeds no trainer uses (trainers seed their envs below 100000).
name: heldout
description: 500 held-out draws from the training distribution (final evaluation of dqjl train)
preset: paper
seed: 300000                  # scenario i has seed 300000 + i
scenarios_per_cell: 500
spacing: null
n: null
v_b: null
