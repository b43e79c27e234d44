"""TorchRL recipes for the centralized DQN family (docs/model.md §10).

- :mod:`~dqjl_marl.train.config`: the strict recipe schema (``configs/train/*.yaml``).
- :mod:`~dqjl_marl.train.variants`: ``dqn``, ``ddqn``, ``dueling``, ``d3qn``.
- :mod:`~dqjl_marl.train.networks`: the paper's MLP and the dueling network.
- :mod:`~dqjl_marl.train.updaters`: the DQN update (TorchRL ``DQNLoss`` and a hand-written
  equivalent).
- :mod:`~dqjl_marl.train.central_dqn`: the trainer (``dqjl train``).
- :mod:`~dqjl_marl.train.checkpoint`: atomic checkpoints.
- :mod:`~dqjl_marl.train.policy`: ``load_policy(run_dir)`` -> a core-state policy.
- the variant comparison (``dqjl variants``) is :mod:`dqjl_marl.experiments.variants`.

Importing this package imports nothing heavy; the modules import torch.
"""
