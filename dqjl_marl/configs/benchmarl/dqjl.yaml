# BenchMARL task config for the PettingZoo env dqjl_v0 (dqjl_marl/integrations/benchmarl.py).
# Load it with `DQJLTask.DQJL.get_from_yaml()` (this file) or `get_from_yaml(path)` (your copy),
# or pass a dict to `DQJLTask.DQJL.get_task(config={...})`. Every key is required; unknown keys
# are an error. The keys are the keyword arguments of `dqjl_marl.envs.dqjl_v0.parallel_env`.
# The env is wrapped in TorchRL's PettingZooWrapper(categorical_actions=True, use_mask=True,
# done_on_any=False, return_state=True): one agent group "vehicle" with K agents, a per-agent
# "action_mask" (yield only while on the segment and not yet yielding) and a global "state"
# (the K x 6 centralized matrix) for centralized critics and mixers (MAPPO, QMIX, VDN...).
preset: paper              # scenario preset (paper, realistic, su2020ev_code, ...) or a preset YAML path
observation: local         # local: 20 own/neighbour/EMV features per agent; global: flattened K x 6 matrix + one-hot slot
reward: team               # team: every agent gets the model's reward -N_0 (-2000 on a collision); individual: own lane-0 / collision terms
max_yields_per_step: null  # null: no limit; an integer m >= 0 keeps only the m most downstream yield requests per step
max_cycles: null           # null: the preset's step limit T_max; an integer >= 1 caps the episode (and BenchMARL's evaluation rollouts)
overrides: {}              # Params overrides of the preset (e.g. {n_max: 10, speed_min: 5.0}); unknown names are an error
