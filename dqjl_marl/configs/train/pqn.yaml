# PQN (Gallici et al., ICLR 2025): Q(lambda) over many parallel envs, no replay buffer, no target
# network, LayerNorm in the network; with the project's safe exploration and DAgger labels of
# safe_sequential (docs/results_learning.md). Plain PQN: demo_policy=none dagger_weight=0 guide_start=0 explore=valid.
# `dqjl train --config pqn [scenario=realistic] [seed=1] [key=value ...]`. Every key is required.
recipe: pqn                   # recipe name in tables and figures
algorithm: pqn                # the PQN trainer (dqjl_marl/train/pqn.py)
scenario: paper               # scenario preset (paper, realistic, ...) or a preset YAML path
env_overrides: {}             # scenario parameter overrides, e.g. {rho: 0.5}
seed: 0                       # seeds env episode keys, exploration, network init, minibatch order
episodes: 3000                # budget: stop after this many finished training episodes
num_envs: 64                  # batched environments stepped together
rollout_steps: 16             # steps per env and iteration (one iteration = num_envs x rollout_steps transitions)
network: relation             # relation (pairs of vehicle rows) | attention (Transformer over rows) | mlp (the paper's, no LayerNorm)
embed_dim: 64                 # width of the set networks' row codes
hidden: [128, 256]            # hidden sizes of network: mlp
gamma: 0.99                   # discount
lam: 0.9                      # lambda of the Q(lambda) returns (a yield pays off after the ~11.5-step reaction)
reward_scale: 0.01            # rewards are multiplied by this inside the learner only
lr: 3.0e-4                    # Adam learning rate
epochs: 2                     # passes over each rollout
minibatches: 4                # minibatches per pass (256 transitions each by default)
grad_clip: 10.0               # max gradient norm, or null
explore: shield               # exploratory actions among: valid | shield (nobody or the safe_sequential action)
eps_start: 0.1                # epsilon-greedy start
eps_end: 0.01                 # epsilon after the decay
eps_steps: 60000              # env transitions of the linear epsilon decay
demo_policy: safe_sequential  # labels of the DAgger loss: safe_sequential | none (plain PQN)
dagger_weight: 1.0            # cross-entropy weight towards the rule's action on the rollout's states; decays to 0
dagger_steps: 300000          # env transitions of that linear decay
guide_start: 0.9              # probability that a row follows the demonstrator in a step (decays to 0)
guide_steps: 100000           # env transitions of the guide's linear decay
eval_suite: heldout           # final evaluation suite: 500 fixed held-out scenarios
eval_episodes: 500            # scenarios of the suite in the final evaluation (0 skips it)
checkpoint_every: 250         # write the `last` checkpoint every this many episodes
best_window: 200              # `best` = best mean training return over this many recent episodes
loss_log_every: 200           # log the mean loss every this many gradient steps
threads: 1                    # torch.set_num_threads
device: cpu                   # cpu (tested) or cuda[:N] for the network
logger: csv                   # csv (metrics.csv) or tensorboard
out_dir: runs                 # parent folder of the run folders
progress: true                # show a tqdm bar
