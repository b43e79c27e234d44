# The paper's budgets: the paper recipe (2000 episodes, one env, one update per step) for the four
# variants over 3 seeds, the learners on their recipes' budgets, all 30 scenarios of every
# paper_grid cell in the MDP (planner with its default settings) and in SUMO.
# `dqjl reproduce --profile paper`. Every key is required.
name: paper
description: learning recipes on their budgets (3 seeds, both models), paper recipe (3 seeds x 2000 episodes), learners on their recipes' budgets, all of paper_grid in the MDP and in SUMO
expected_minutes: 225           # stated wall time on the project's 2-core machine [min] (see below)
# Estimate on 2 cores (from the quick profile's stage timings): 12 paper-recipe runs x ~500 s / 2
# = ~50 min; 15 learner runs of 1000 episodes x ~4 min / 2 = ~30 min; the MDP evaluation of
# 5 rules + 27 trained runs on all 1680 paper_grid scenarios ~30 min (the default planner alone:
# ~21 min per core); SUMO 1680 scenarios x 7 systems x ~30-45 ms + the closed loop ~10 min; more
# on a loaded machine. The learning recipes (best:) add ~75 min: 6 best_central runs of 6000
# episodes (~12 min each, extrapolated from the quick profile's 600-episode runs: ~1400 updates in
# ~170 s on a loaded core) and 6 best_marl runs of 1500 episodes (~10 min each, from 300 episodes
# in ~130 s), 12 runs / 2 cores; their evaluation on both models ~5 min. Not measured end to end.
# Rerun the command to resume an interrupted run.
centralized:
  recipe: paper                 # configs/train/paper_<variant>.yaml
  variants: [dqn, ddqn, dueling, d3qn]
  seeds: [0, 1, 2]
  episodes: null                # the recipe's 2000
  overrides: {}
decentralized:
  - {recipe: marl_iql, seeds: [0, 1, 2], overrides: {}}
  - {recipe: marl_vdn, seeds: [0, 1, 2], overrides: {}}
  - {recipe: marl_qmix, seeds: [0, 1, 2], overrides: {}}
  - {recipe: marl_mappo, seeds: [0, 1, 2], overrides: {}}
  - {recipe: marl_ippo, seeds: [0, 1, 2], overrides: {}}
best:                           # the project's learning recipes on their own budgets, both models
  - {recipe: best_central, scenario: paper, seeds: [0, 1, 2], optional: false, overrides: {}}
  - {recipe: best_central, scenario: realistic, seeds: [0, 1, 2], optional: false, overrides: {}}
  - {recipe: best_marl, scenario: paper, seeds: [0, 1, 2], optional: true, overrides: {}}
  - {recipe: best_marl, scenario: realistic, seeds: [0, 1, 2], optional: true, overrides: {}}
evaluate:
  suite: paper_grid
  scenarios_per_cell: null      # all 30
  policies: [none, siren, all_now, safe_sequential, planner]
  trained: true
  shard_size: 30
  time_space_index: null
sumo:
  suite: paper_grid
  scenarios_per_cell: null      # all 30
  timeout_s: 60
  studies:
    - name: learned
      systems: [none, siren, rl_replay, rl_closed_loop, bluelight]
      policy: best_trained
    - name: all_now
      systems: [siren, rl_replay]
      policy: all_now
