name: ref_cell_realistic_300
description: the paper's reference cell (v_b 5 m/s, 12.5 m/veh, n = 12), 300 scenarios (the first 30 are ref_cell_realistic's), realistic model
preset: realistic
seed: 100000
scenarios_per_cell: 300
spacing: [12.5]
n: null
v_b: [5.0]
