# QMIX over the PettingZoo env `dqjl_v0`: the shared per-agent Q-network (TorchRL MultiAgentMLP)
# as in IQL, mixed into a team Q by a monotonic hypernetwork conditioned on the global state (the
# centralized K x 6 matrix): TorchRL QMixer + QMixerLoss on the team reward.
# `dqjl train --config marl_qmix [key=value ...]`. Every key is required; the keys
# of the other learners are not (a file that still has them, as older recipes do, loads).
recipe: marl                  # recipe name in tables and figures
learner: qmix                 # iql | vdn | qmix (value-based) | mappo | ippo (clipped PPO)
scenario: paper               # scenario preset (paper, realistic, ...) or a preset YAML path
env_overrides: {}             # scenario parameter overrides, e.g. {rho: 0.5} (training and final eval)
observation: local            # local (20 features, decentralized execution) | global (7K: full matrix + slot one-hot)
reward: team                  # team (every agent gets the model's reward) | individual (own lane-0 / collision part)
env_backend: batched         # batched: num_envs rows of DQJLMultiAgentEnv in one core step (fast) | pettingzoo: PettingZooWrapper over dqjl_v0 (reference; num_envs 1)
num_envs: 64                  # parallel envs of the batched backend; every batched step adds num_envs transitions, gradient rounds keep train_every env steps apart
seed: 0                       # seeds episode keys, exploration, network init and replay sampling
episodes: 1000                # budget: stop after this many finished episodes
gamma: 0.99                   # discount
lr: 5.0e-4                    # Adam learning rate
hidden: [64, 64]              # shared per-agent MLP D -> 64 -> 64 -> 2
grad_clip: 10.0               # max gradient norm, or null
# value-based (iql, vdn, qmix)
buffer_size: 20000           # replay capacity [env steps, all K agents each: ~4.5 kB local, ~23 kB global obs]
batch_size: 32                # minibatch [env steps]
learning_starts: 500          # env steps before the first gradient step (>= batch_size)
train_every: 4                # env steps between rounds of gradient steps
updates_per_train: 1          # gradient steps per round
eps_start: 0.1                # per-agent epsilon over valid actions: start (with 20 agents, 0.5+ makes random yields pile up into collisions within ~15 steps)
eps_end: 0.01                 # per-agent epsilon after the decay
eps_steps: 5000              # env steps of the linear epsilon decay
target_update: 200            # hard target update every this many gradient steps (HardUpdate)
loss: l2                      # TD loss: l2 or smooth_l1
mixer_embed_dim: 32           # mixing network embedding
# run
eval_suite: heldout           # final evaluation suite: 500 fixed held-out scenarios
eval_episodes: 500            # scenarios of the suite in the final evaluation (0 skips it)
checkpoint_every: 100         # write the `last` checkpoint every this many episodes
best_window: 100              # `best` = best mean training return over this many recent episodes
loss_log_every: 100           # log the mean loss every this many gradient steps
threads: 1                    # torch.set_num_threads
logger: csv                   # csv (metrics.csv) or tensorboard (metrics.csv + runs/<run>/tb)
out_dir: runs                 # parent folder of the run folders
progress: true                # show a tqdm bar
