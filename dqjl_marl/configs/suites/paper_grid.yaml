# The paper's sensitivity grid (docs/model.md §11): spacing L/n over both lanes times background speed.
# 8 spacings x 7 speeds = 56 cells, 30 scenarios per cell (the paper ran 5), fixed seeds.
name: paper_grid
description: spacing 7.5-18.75 m/veh (n = 20..8) x v_b 2-8 m/s, 30 scenarios per cell
preset: paper                 # scenario preset (a suite can be re-run on another with --preset)
seed: 100000                  # scenario i has seed 100000 + i
scenarios_per_cell: 30
spacing: [7.5, 8.33, 9.38, 10.0, 11.54, 12.5, 15.0, 18.75]   # [m/veh] -> n = 20,18,16,15,13,12,10,8
n: null
v_b: [2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]                      # [m/s]
