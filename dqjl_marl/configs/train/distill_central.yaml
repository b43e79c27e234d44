# best_central taught by the Monte Carlo planner instead of safe_sequential: the same DQfD
# trainer, network and ingredients; the demonstrations, the DAgger labels and the shield's
# exploration set come from the planner (candidates none|safe|next, belief=reported,
# deadlock_cost=2000; dqjl_marl/train/dqfd.py PLANNER_TEACHER). The planner decides every
# training step, so a run takes ~30-60 min on the 2-core machine (best_central: <= 10).
# Experimental: the network issues the teacher's pipelined pull-overs where the teacher would
# wait (the Q-network alone collides in 6-10% of held-out episodes), and neither
# observation=reported nor a more cautious teacher removed that (docs/results_learning.md,
# research log, "Session 6: a stronger teacher", "Session 7", "Session 8"). The learned risk
# head (risk_head: true, trained on the teacher's rollout outcomes) masks most of them. Trained
# and evaluated at risk_tau 0.02, with the student's own greedy actions verified by 32 teacher
# rollouts (risk_verify), three seeds collide in 0.4-0.8% of the full paper_grid under
# realistic and beat safe_sequential's return, with the EMV 0.1-2.5% slower than siren
# ("Session 10"); the evaluated policy is still the network alone. The defaults run the
# stages after training that meet the realistic bar: q_refit_steps 8000 (refit the Q-network to
# convergence on the run's stored teacher labels, ~8 min), then risk_rounds 3 (DAgger rounds of
# the risk head, ~13 min each on one core) with risk_observation reported (the risk head reads
# the reacted flag), and risk_ensemble 3 (best masks its Q-network by the mean collision
# probability of three fits of the last round's head, ~4.5 min each). Three seeds trained from
# scratch so: 0.48 / 0.60 / 0.24% collisions on the full paper_grid under realistic, EMV 1.4 /
# 1.2 / 1.1% faster than siren, return 55 / 49 / 63 above safe_sequential's ("Session 20",
# "Session 21"; the last round's head alone: 0.65 / 1.07 / 0.12%; Session 18: three seeds, one
# head, 0.2-0.9%, 1.0-1.6%).
# A run takes ~90 min on one core (training ~35, the stages ~55). risk_observation=central
# q_refit_steps=0 risk_rounds=0 risk_ensemble=1 is the recipe before Session 20 (no stages);
# `dqjl train --resume RUN q_refit_steps=8000 risk_rounds=3 risk_ensemble=3` adds them to one.
# `dqjl train --config distill_central [scenario=paper] [seed=1] [key=value ...]`. Every key is required.
recipe: distill               # recipe name in tables and figures
algorithm: dqfd               # the learning-recipe trainer (dqjl_marl/train/dqfd.py)
scenario: realistic           # scenario preset (paper, realistic, ...) or a preset YAML path
env_overrides: {}             # scenario parameter overrides, e.g. {rho: 0.5}
seed: 0                       # seeds env episode keys, demonstrations, exploration, network init, replay
episodes: 500                 # budget: stop after this many finished training episodes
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
updates_per_step: 4           # gradient steps after each batched env step (1: seed 0 collided in 14%)
target_update: 500            # hard target update every this many gradient steps
grad_clip: 10.0               # max gradient norm, or null
demo_policy: planner          # demonstrator: planner | safe_sequential | none (no demonstrations)
teacher: {}                   # planner options on top of dqfd.PLANNER_TEACHER (demo_policy planner only), e.g. {collision_cost: 10000}
risk_head: true               # a learned risk head masks actions it predicts to collide (demo_policy planner only; dqjl_marl/train/risk_head.py)
risk_tau: 0.02                # risk_head: actions with predicted collision probability above this are masked (nobody never is)
risk_verify: 32               # risk_head: this many rollouts of the student's greedy action (with and without the mask) where the teacher ran fewer (0: off)
risk_observation: reported    # risk_head: rows the risk head reads: central | reported (+ the reacted flag); the Q-network reads `observation`
risk_rounds: 3                # risk_head: DAgger rounds of the risk head after training (dqjl_marl/train/risk_rounds.py): deploy best, label its states by teacher rollouts, refit a fresh head, ~13 min a round on one core; 0: off
risk_round_steps: 2500        # risk_rounds: batched steps (x num_envs scenarios) of each round's label collection
risk_round_updates: 8000      # risk_rounds: Adam steps of each round's fresh head
q_refit_steps: 8000           # after training: refit a fresh Q-network to convergence on the run's stored teacher labels, this many Adam steps (dqjl_marl/train/q_refit.py), before any risk_rounds; 0: off
q_refit_batch: 256            # q_refit_steps: rows per step
risk_ensemble: 3              # risk_rounds: the deployed head averages the predicted collision probability of this many fits of the last round's fresh head on its labels (dqjl_marl/train/risk_rounds.py); 1: the one fit (required with risk_rounds 0)
demo_transitions: 20000       # transitions of demonstrator episodes kept in replay for good (0: none)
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
