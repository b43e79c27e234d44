# The smallest end-to-end reproduction, for the tests (tests/experiments/test_reproduce.py):
# every stage and every section of the report, on toy budgets (well under a minute).
# `dqjl reproduce --profile tiny`. Every key is required.
name: tiny
description: toy budgets on smoke_grid (tests only; the numbers mean nothing)
expected_minutes: 1             # stated wall time on the project's 2-core machine [min]
centralized:                    # the four DQN variants (dqjl variants)
  recipe: fast                  # configs/train/<recipe>_<variant>.yaml
  variants: [dqn, ddqn, dueling, d3qn]
  seeds: [0]
  episodes: 16                  # per run (null: the recipe's)
  overrides: {num_envs: 4, learning_starts: 64, batch_size: 32, eval_episodes: 8,
              checkpoint_every: 8, best_window: 8}
decentralized:                  # MARL recipes trained with `dqjl train --config <recipe>`
  - {recipe: marl_iql, seeds: [0], overrides: {episodes: 8, eval_episodes: 4, learning_starts: 32}}
best:                           # the project's learning recipes, one run per (entry, seed), each on its model
  - {recipe: best_central, scenario: paper, seeds: [0], optional: false,
     overrides: {episodes: 4, num_envs: 4, buffer_size: 2000, learning_starts: 64, batch_size: 32,
                 demo_transitions: 500, pretrain_updates: 20, eval_episodes: 0,
                 checkpoint_every: 2, best_window: 2}}
  - {recipe: best_central, scenario: realistic, seeds: [0], optional: false,
     overrides: {episodes: 4, num_envs: 4, buffer_size: 2000, learning_starts: 64, batch_size: 32,
                 demo_transitions: 500, pretrain_updates: 20, eval_episodes: 0,
                 checkpoint_every: 2, best_window: 2}}
evaluate:                       # policies in the MDP (dqjl evaluate + dqjl compare)
  suite: smoke_grid             # 2 x 2 cells (includes the reference cell 12.5 m/veh, 5 m/s)
  scenarios_per_cell: 2         # first N scenarios of every cell (null: all)
  policies: [none, siren, all_now, safe_sequential, "planner:n_samples=2,horizon=10,verify_samples=16"]
  trained: true                 # also every trained run
  shard_size: 3
  time_space_index: null        # null: first evaluated scenario of the reference cell
sumo:                           # SUMO sensitivity studies (dqjl sensitivity)
  suite: smoke_grid
  scenarios_per_cell: 1
  timeout_s: 60                 # per episode [s]
  studies:
    - name: learned             # the best trained run (by MDP return) as the RL system
      systems: [none, siren, rl_replay]
      policy: best_trained
    - name: all_now             # coordinated yielding, a rule-based stand-in (docs/results_sumo.md)
      systems: [siren, rl_replay]
      policy: all_now
