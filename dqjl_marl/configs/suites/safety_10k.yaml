# 10,000 draws from the training distribution for the collision-rate check of safe_sequential
# (issue 4); seeds 500000 + i, disjoint from every other suite and from training seeds.
name: safety_10k
description: 10000 training-distribution draws (safety check of collision-free rules)
preset: paper
seed: 500000                  # scenario i has seed 500000 + i
scenarios_per_cell: 10000
spacing: null
n: null
v_b: null
