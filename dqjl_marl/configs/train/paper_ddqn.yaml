# The paper's recipe (docs/model.md §10) for Double DQN: one env, one gradient step per env step.
# `dqjl train --config configs/train/paper_ddqn.yaml [key=value ...]`. Every key is required.
recipe: paper                # recipe name in tables and figures
variant: ddqn           # dqn | ddqn (Double: DQNLoss(double_dqn=True)) | dueling (network) | d3qn
scenario: paper               # scenario preset (paper, realistic, su2020ev_code, ...) or a preset YAML path
env_overrides: {}             # scenario parameter overrides, e.g. {rho: 0.5} (training and final eval)
seed: 0                       # seeds env episode keys, exploration, network init and replay sampling
episodes: 2000                # budget: stop after this many finished episodes (paper: 2000)
num_envs: 1                   # batched environments stepped together (paper: 1)
updates_per_step: 1           # gradient steps after each batched env step (paper: 1)
buffer_size: 100000           # replay capacity [transitions] (paper: 100,000)
batch_size: 64                # minibatch size (paper: 64)
learning_starts: 64           # env transitions before the first gradient step (>= batch_size)
gamma: 0.99                   # discount (paper: 0.99)
lr: 5.0e-4                   # Adam learning rate (paper: 5e-4)
eps_start: 1.0                # epsilon-greedy start (paper: 1)
eps_end: 0.001                # epsilon after the decay (paper: 0.001)
eps_steps: 10000              # env transitions of the linear epsilon decay (paper: 10,000)
target_update: 100            # hard target update every this many gradient steps (paper: 100)
hidden: [128, 256]            # MLP 6K -> 128 -> 256 -> K+1 (paper: the paper's)
loss: l2                      # TD loss: l2 (mean squared) or smooth_l1 (Huber)
grad_clip: null               # max gradient norm, or null
update_impl: fast             # fast (hand-written gradients; equal to float rounding) or torchrl (DQNLoss + HardUpdate)
eval_suite: heldout           # final evaluation suite: 500 fixed held-out scenarios
eval_episodes: 500            # scenarios of the suite in the final evaluation (0 skips it)
checkpoint_every: 500         # write the `last` checkpoint every this many episodes
best_window: 100              # `best` = best mean training return over this many recent episodes
loss_log_every: 100           # log the mean loss every this many gradient steps
threads: 1                    # torch.set_num_threads
logger: csv                   # csv (metrics.csv) or tensorboard (metrics.csv + runs/<run>/tb)
out_dir: runs                 # parent folder of the run folders
progress: true                # show a tqdm bar
