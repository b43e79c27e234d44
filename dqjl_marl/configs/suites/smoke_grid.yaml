# A tiny grid for tests and smoke runs: 2 spacings x 2 speeds x 3 scenarios.
name: smoke_grid
description: 2 x 2 cells, 3 scenarios each (tests)
preset: paper
seed: 400000
scenarios_per_cell: 3
spacing: [10.0, 12.5]
n: null
v_b: [3.0, 5.0]
