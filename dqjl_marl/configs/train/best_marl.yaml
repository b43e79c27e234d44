# The project's recommended decentralized recipe: every vehicle an agent of the batched
# multi-agent TorchRL env (DQJLMultiAgentEnv, observation: global, team reward), one shared
# per-agent relation network giving each agent Q(continue), Q(yield); independent n-step
# Double Q-learning from demonstrations (DQfD) with DAgger labels and safe exploration
# (dqjl_marl/train/marl_dqfd.py). Each agent acts on its own values at evaluation. Every
# ingredient can be switched off for an ablation (docs/results_learning.md, "Decentralized").
# `dqjl train --config best_marl [scenario=realistic] [seed=1] [key=value ...]`. Every key is required.
recipe: best                  # recipe name in tables and figures
algorithm: marl_dqfd          # the decentralized learning-recipe trainer
scenario: paper               # scenario preset (paper, realistic, ...) or a preset YAML path
env_overrides: {}             # scenario parameter overrides, e.g. {rho: 0.5}
seed: 0                       # seeds env episode keys, demonstrations, exploration, network init, replay
episodes: 1500                # budget: stop after this many finished training episodes
num_envs: 32                  # batched environments (rows of DQJLMultiAgentEnv) stepped together
network: relation             # relation (shared per-agent head over the relation encoding of the rows) | mlp (flat MLP over one agent's global observation)
embed_dim: 64                 # width of the relation network's row codes
hidden: [128, 128]            # hidden sizes of network: mlp
n_step: 8                     # per-agent n-step targets on the team reward
gamma: 0.99                   # discount
reward_scale: 0.01            # rewards are multiplied by this inside the learner only
lr: 5.0e-4                    # Adam learning rate
batch_size: 64                # minibatch [env rows, all K agents each] (agent + demonstration rows)
buffer_size: 100000           # agent replay capacity [env rows]
learning_starts: 1000         # agent rows before the first update after pre-training
updates_per_step: 1           # gradient steps after each batched env step
target_update: 500            # hard target update every this many gradient steps
grad_clip: 10.0               # max gradient norm, or null
demo_policy: safe_sequential  # demonstrator (labels, demonstrations, safe exploration): safe_sequential | none
demo_transitions: 30000       # env rows of demonstrator episodes kept in replay for good (0: none)
demo_ratio: 0.25              # share of each batch drawn from the demonstrations
demo_loss: ce                 # per-agent demonstration loss (demonstrations and DAgger): ce (cross-entropy of the two values as logits) | margin (large-margin, margin below)
margin: 0.1                   # demo_loss: margin's margin (scaled reward units: 10 reward points)
margin_weight: 1.0            # weight of the demonstration loss (demo_loss) on the demonstrations (0: off)
pretrain_updates: 2000        # updates on the demonstrations alone before interacting
dagger_weight: 1.0            # demonstration-loss weight on the agents' own steps labelled by safe_instructions (DAgger), decaying to 0
dagger_steps: 300000          # env rows of that linear decay
explore: safe                 # an exploring agent yields only where: safe (safe_instructions says so) | valid (its action mask allows it)
eps_start: 0.1                # per-agent epsilon start
eps_end: 0.01                 # per-agent epsilon after the decay
eps_steps: 100000             # env rows of the linear epsilon decay
eval_suite: heldout           # final evaluation suite: 500 fixed held-out scenarios
eval_episodes: 500            # scenarios of the suite in the final evaluation (0 skips it)
checkpoint_every: 250         # write the `last` checkpoint (and validate, best_by: val) every this many episodes
best_by: val                  # `best` checkpoint: val (best greedy return on the validation scenarios, at every checkpoint) | train (best mean training return over best_window)
best_window: 300              # `best` = best mean training return over this many recent episodes (best_by: train)
val_suite: train_dist         # validation suite of best_by: val (not paper_grid, the test suite; not heldout, the final evaluation's)
val_episodes: 200             # its first this many scenarios, under the run's scenario model
loss_log_every: 200           # log the mean loss every this many gradient steps
threads: 1                    # torch.set_num_threads
device: cpu                   # cpu (tested) or cuda[:N] for the network
logger: csv                   # csv (metrics.csv) or tensorboard
out_dir: runs                 # parent folder of the run folders
progress: true                # show a tqdm bar
