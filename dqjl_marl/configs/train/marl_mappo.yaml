# MAPPO over the PettingZoo env `dqjl_v0`: clipped PPO (TorchRL ClipPPOLoss + GAE) with a shared
# per-agent masked categorical actor (MultiAgentMLP + MaskedCategorical over the yield mask) and a
# centralized critic (MultiAgentMLP(centralized=True): every agent's value from all observations).
# `dqjl train --config marl_mappo [key=value ...]`. Every key is required; the keys
# of the other learners are not (a file that still has them, as older recipes do, loads).
recipe: marl                  # recipe name in tables and figures
learner: mappo                # iql | vdn | qmix (value-based) | mappo | ippo (clipped PPO)
scenario: paper               # scenario preset (paper, realistic, ...) or a preset YAML path
env_overrides: {}             # scenario parameter overrides, e.g. {rho: 0.5} (training and final eval)
observation: local            # local (20 features, decentralized execution) | global (7K: full matrix + slot one-hot)
reward: team                  # team (every agent gets the model's reward) | individual (own lane-0 / collision part)
env_backend: batched         # batched: num_envs rows of DQJLMultiAgentEnv in one core step (fast) | pettingzoo: PettingZooWrapper over dqjl_v0 (reference; num_envs 1)
num_envs: 64                  # parallel envs of the batched backend; a PPO batch collects all rows until episodes_per_batch episodes have finished
seed: 0                       # seeds episode keys, exploration, network init and replay sampling
episodes: 1000                # budget: stop after this many finished episodes
gamma: 0.99                   # discount
lr: 3.0e-4                    # Adam learning rate
hidden: [64, 64]              # shared per-agent MLP D -> 64 -> 64 -> 2
grad_clip: 10.0               # max gradient norm, or null
# PPO (mappo, ippo)
episodes_per_batch: 8         # PPO batch: whole episodes (pettingzoo), or finished episodes over all rows (batched: rows run on across batches, GAE bootstraps at the cut)
ppo_epochs: 4                 # passes over each batch
minibatch_size: 256           # env steps per minibatch
clip_epsilon: 0.2             # PPO ratio clip
gae_lambda: 0.95              # GAE lambda
entropy_coef: 0.01            # entropy bonus
critic_coef: 1.0              # value loss weight
actor_yield_bias: -3.0        # added to the initial yield logit: P(yield) ~5%/step at the start, not 50% (20 uniform agents collide in ~15 steps)
# run
eval_suite: heldout           # final evaluation suite: 500 fixed held-out scenarios
eval_episodes: 500            # scenarios of the suite in the final evaluation (0 skips it)
checkpoint_every: 100         # write the `last` checkpoint every this many episodes
best_window: 100              # `best` = best mean training return over this many recent episodes
threads: 1                    # torch.set_num_threads
logger: csv                   # csv (metrics.csv) or tensorboard (metrics.csv + runs/<run>/tb)
out_dir: runs                 # parent folder of the run folders
progress: true                # show a tqdm bar
