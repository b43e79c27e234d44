# The project's recommended centralized recipe: n-step Double DQN from demonstrations (DQfD)
# with a relation network over the vehicle rows, on the batched core. Every ingredient can be
# switched off for an ablation (docs/results_learning.md).
# `dqjl train --config best_central [scenario=realistic] [seed=1] [key=value ...]`. Every key is required.
recipe: best                  # recipe name in tables and figures
algorithm: dqfd               # the learning-recipe trainer (dqjl_marl/train/dqfd.py)
scenario: paper               # scenario preset (paper, realistic, ...) or a preset YAML path
env_overrides: {}             # scenario parameter overrides, e.g. {rho: 0.5}
seed: 0                       # seeds env episode keys, demonstrations, exploration, network init, replay
episodes: 1000                # budget: stop after this many finished training episodes
num_envs: 32                  # batched environments stepped together
network: relation             # relation (pairs of vehicle rows) | attention (Transformer over rows) | mlp (the paper's)
observation: central          # rows the network reads: central (the paper's [x, y, v, z, b*, l]) | reported (+ the reacted flag a connected vehicle reports; docs/model.md §6)
embed_dim: 64                 # width of the set networks' row codes
hidden: [128, 256]            # hidden sizes of network: mlp
n_step: 8                     # n-step targets (a yield pays off after the ~11.5-step reaction)
td_weight: 1.0                # weight of the n-step TD loss (0: pure imitation, the ablation)
gamma: 0.99                   # discount
reward_scale: 0.01            # rewards are multiplied by this inside the learner only
lr: 1.0e-3                    # Adam learning rate
batch_size: 128               # minibatch (agent + demonstration transitions)
buffer_size: 200000           # agent replay capacity [transitions]
learning_starts: 2000         # agent transitions before the first update after pre-training
updates_per_step: 1           # gradient steps after each batched env step
target_update: 500            # hard target update every this many gradient steps
grad_clip: 10.0               # max gradient norm, or null
demo_policy: safe_sequential  # demonstrator: safe_sequential | planner (distill_central.yaml) | none (no demonstrations)
teacher: {}                   # planner options of demo_policy planner (distill_central.yaml); {} otherwise
risk_head: false              # a learned risk head masks actions it predicts to collide (demo_policy planner only; dqjl_marl/train/risk_head.py)
risk_tau: 0.05                # risk_head: actions with predicted collision probability above this are masked (nobody never is)
risk_verify: 0                # risk_head: this many rollouts of the student's greedy action (with and without the mask) where the teacher ran fewer (0: off)
risk_observation: central     # risk_head: rows the risk head reads: central | reported (+ the reacted flag); the Q-network reads `observation`
risk_rounds: 0                # risk_head: DAgger rounds of the risk head after training (dqjl_marl/train/risk_rounds.py): deploy best, label its states by teacher rollouts, refit a fresh head; 0: off
risk_round_steps: 2500        # risk_rounds: batched steps (x num_envs scenarios) of each round's label collection
risk_round_updates: 8000      # risk_rounds: Adam steps of each round's fresh head
q_refit_steps: 0              # after training: refit a fresh Q-network to convergence on the run's stored teacher labels, this many Adam steps (dqjl_marl/train/q_refit.py), before any risk_rounds; 0: off
q_refit_batch: 256            # q_refit_steps: rows per step
risk_ensemble: 1              # risk_rounds: the deployed head averages the predicted collision probability of this many fits of the last round's fresh head on its labels (dqjl_marl/train/risk_rounds.py); 1: the one fit
demo_transitions: 50000       # transitions of demonstrator episodes kept in replay for good (0: none)
demo_ratio: 0.25              # share of each batch drawn from the demonstrations
demo_loss: ce                 # demonstration loss: ce (masked cross-entropy of the Q-values) | margin (DQfD's large margin)
margin: 0.1                   # demo_loss margin: the margin in scaled reward units (10 reward points)
margin_weight: 1.0            # weight of the demonstration loss on the demonstrations (0: off)
pretrain_updates: 2000        # updates on the demonstrations alone before interacting
dagger_weight: 1.0            # demonstration loss weight on the agent's own transitions, labelled by the demonstrator (DAgger); decays to 0
dagger_steps: 300000          # env transitions of that linear decay (the default budget is ~95,000: it ends near 0.7)
explore: shield               # exploratory actions among: valid | shield (nobody or the safe_sequential action) | candidates (+ the next lane-0 vehicle)
eps_start: 0.05               # epsilon-greedy start
eps_end: 0.01                 # epsilon after the decay
eps_steps: 60000              # env transitions of the linear epsilon decay
guide_start: 0.0              # probability that a step follows the demonstrator (decays to 0)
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
