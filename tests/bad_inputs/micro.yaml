# A micro reproduce profile for the fault-injection test (train + evaluate stages only).
name: micro
description: fault-injection test budgets (the numbers mean nothing)
expected_minutes: 1
centralized:
  recipe: fast
  variants: [dqn]
  seeds: [0]
  episodes: 4
  overrides: {num_envs: 2, learning_starts: 32, batch_size: 16, buffer_size: 256, eval_episodes: 4,
              checkpoint_every: 1, best_window: 4, threads: 1}
decentralized: []
best: []
evaluate:
  suite: smoke_grid
  scenarios_per_cell: 1
  policies: [none, siren]
  trained: true
  shard_size: 1
  time_space_index: null
sumo:
  suite: smoke_grid
  scenarios_per_cell: 1
  timeout_s: 60
  studies:
    - {name: rules, systems: [none, siren], policy: null}
