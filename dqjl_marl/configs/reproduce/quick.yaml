# The quick reproduction: every figure and table of the paper's study on reduced budgets, at
# most 15 minutes on the project's 2-core machine including the install (README's first command).
# `dqjl reproduce --profile quick`. Every key is required.
name: quick
description: learning recipes on reduced budgets (both models), fast recipe (1 seed), learners on short budgets, 5 scenarios per paper_grid cell in the MDP, 3 in SUMO
expected_minutes: 11            # stated wall time [min]; see the measurements below
# Measured 2026-12-13 before the learning recipes: 5.2 min of stages when idle (6.2 min from a
# fresh clone with the install, pip cache warm), 10.6 min when shared with other jobs.
# Measured 2026-12-17 (session 5, the recipes as shipped; docs/report_quick is that run), 2
# workers on the 2-core machine shared with other jobs (load average 2.6-3): 753 s = 12.6 min
# of stages (train 575 s, evaluate 115 s, sumo 63 s), plus the install of a fresh clone
# (~1-2 min with the pip cache warm). Idle it is shorter; not measured idle.
centralized:                    # the four DQN variants (dqjl variants)
  recipe: fast                  # configs/train/fast_<variant>.yaml (8 envs, 1000 episodes)
  variants: [dqn, ddqn, dueling, d3qn]
  seeds: [0]
  episodes: 1000                # per run (the paper: 2000 with the paper recipe)
  overrides: {eval_episodes: 200}   # final held-out evaluation on 200 of the 500 scenarios
decentralized:                  # MARL recipes trained with `dqjl train --config <recipe>`
  - {recipe: marl_iql, seeds: [0], overrides: {episodes: 300, eval_episodes: 100}}
  - {recipe: marl_vdn, seeds: [0], overrides: {episodes: 300, eval_episodes: 100}}
  - {recipe: marl_qmix, seeds: [0], overrides: {episodes: 300, eval_episodes: 100}}
  - {recipe: marl_mappo, seeds: [0], overrides: {episodes: 300, eval_episodes: 100}}
  - {recipe: marl_ippo, seeds: [0], overrides: {episodes: 300, eval_episodes: 100}}
best:                           # the project's learning recipes (configs/train/best_*.yaml) on both models;
                                # each run is evaluated on its own model beside none/siren/safe_sequential
                                # (optional: skipped when the recipe is not shipped)
  - {recipe: best_central, scenario: paper, seeds: [0], optional: false,
     overrides: {episodes: 400, pretrain_updates: 1500, eval_episodes: 100}}
  - {recipe: best_central, scenario: realistic, seeds: [0], optional: false,
     overrides: {episodes: 400, pretrain_updates: 1500, eval_episodes: 100}}
  - {recipe: best_marl, scenario: paper, seeds: [0], optional: true,
     overrides: {episodes: 300, pretrain_updates: 500, eval_episodes: 100}}
  - {recipe: best_marl, scenario: realistic, seeds: [0], optional: true,
     overrides: {episodes: 300, pretrain_updates: 500, eval_episodes: 100}}
evaluate:                       # policies in the MDP (dqjl evaluate + dqjl compare)
  suite: paper_grid             # 8 spacings x 7 speeds
  scenarios_per_cell: 5         # the first 5 of the 30 scenarios of every cell (280; paper: 5)
  policies: [none, siren, all_now, safe_sequential, "planner:n_samples=4,horizon=20,verify_samples=64"]
  trained: true                 # also every trained run (variants and learners)
  shard_size: 150
  time_space_index: null        # null: first evaluated scenario of the reference cell
sumo:                           # SUMO sensitivity studies (dqjl sensitivity)
  suite: paper_grid
  scenarios_per_cell: 3         # 168 scenarios per system
  timeout_s: 60                 # per episode [s]
  studies:
    - name: learned             # the best trained run (by MDP return) as the RL system
      systems: [none, siren, rl_replay, rl_closed_loop, bluelight]
      policy: best_trained
    - name: all_now             # coordinated yielding, a rule-based stand-in (docs/results_sumo.md)
      systems: [siren, rl_replay]
      policy: all_now
