name: ref_cell_realistic
description: the paper's reference cell (v_b 5 m/s, 12.5 m/veh, n = 12), 30 scenarios, realistic model
preset: realistic
seed: 100000
scenarios_per_cell: 30
spacing: [12.5]
n: null
v_b: [5.0]
