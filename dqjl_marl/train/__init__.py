"""TorchRL recipes: the centralized DQN family (docs/model.md §10), the multi-agent learners and
the learning recipes.

- :mod:`~dqjl_marl.train.registry`: every algorithm by name (recipe schema, trainer);
  ``load_config``, ``train``, ``resume``, ``load_policy`` (``dqjl train``).
- :mod:`~dqjl_marl.train.base`: the trainer base (loop, run folder, checkpoints, final
  evaluation); :mod:`~dqjl_marl.train.resume`: resuming a run folder.
- :mod:`~dqjl_marl.train.dqn_config`, :mod:`~dqjl_marl.train.marl_config`: recipe schemas.
- :mod:`~dqjl_marl.train.central_dqn`: the DQN family's trainer; its variants
  (:mod:`~dqjl_marl.train.variants`), networks (:mod:`~dqjl_marl.train.networks`) and update
  (:mod:`~dqjl_marl.train.updaters`: TorchRL ``DQNLoss`` and a hand-written equivalent).
- :mod:`~dqjl_marl.train.marl`: IQL, VDN, QMIX, MAPPO, IPPO; :mod:`~dqjl_marl.train.dqfd`,
  :mod:`~dqjl_marl.train.marl_dqfd`: the learning recipes.
- :mod:`~dqjl_marl.train.checkpoint`: atomic checkpoints.
- :mod:`~dqjl_marl.train.policy`: ``load_policy(run_dir)`` -> a core-state policy.
- the variant comparison (``dqjl variants``) is :mod:`dqjl_marl.experiments.variants`.

Importing this package imports nothing heavy; the modules import torch.
"""
