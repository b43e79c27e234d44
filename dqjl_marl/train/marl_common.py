"""The parts the five multi-agent learners share (:mod:`dqjl_marl.train.marl`): the env, the
per-agent observation scaling, the shared per-agent network and the greedy policy of a trained
run over the core State.

The env (``env_backend``) is :class:`dqjl_marl.envs.torchrl_marl.DQJLMultiAgentEnv` with
``num_envs`` rows (``batched``, the default: one core step for all rows, finished rows reset on
their own, episode keys from the trainer's generator) or TorchRL's ``PettingZooWrapper`` over
:class:`dqjl_marl.envs.parallel.DQJLParallelEnv` (``pettingzoo``: ``categorical_actions``,
``use_mask``, ``done_on_any=False``, ``return_state``); both have all agents in one group
``vehicle`` and the same keys.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from torch import nn

from dqjl_marl import core
from dqjl_marl.core.params import Params
from dqjl_marl.policies.rules import Policy
from dqjl_marl.train.marl_config import MarlConfig
from dqjl_marl.train.networks import feature_scales

GROUP = "vehicle"
G = GROUP


def _k(name: str) -> tuple[str, str]:
    return (GROUP, name)


# env ------------------------------------------------------------------------------------------
def _wrapper_class():
    """TorchRL's ``PettingZooWrapper`` with direct ``agents``/``state`` lookups.

    The wrapper reads ``self.agents`` about ten times per step and ``self.state`` once; TorchRL's
    ``_EnvWrapper.__getattr__`` forwards each to the PettingZoo env after two ``dir(self)``
    calls, which cost ~0.2 ms apiece (measured: 2.5 of the 5 ms per step). These two properties
    forward them directly; nothing else changes.
    """
    from torchrl.envs import PettingZooWrapper

    class DQJLPettingZooWrapper(PettingZooWrapper):
        @property
        def agents(self) -> list[str]:
            return self._env.agents

        def state(self) -> np.ndarray:
            return self._env.state()

    return DQJLPettingZooWrapper


def make_env(cfg: MarlConfig, params: Params, backend: str | None = None):
    """The recipe's env (``backend`` overrides ``cfg.env_backend``): ``batched``, the native
    :class:`~dqjl_marl.envs.torchrl_marl.DQJLMultiAgentEnv` with ``num_envs`` rows;
    ``pettingzoo``, TorchRL's ``PettingZooWrapper`` over the DQJL ParallelEnv. Both have one
    group ``vehicle`` of all agents and the same keys."""
    if (backend or cfg.env_backend) == "batched":
        from dqjl_marl.envs.torchrl_marl import DQJLMultiAgentEnv

        return DQJLMultiAgentEnv(params, batch_size=cfg.num_envs, seed=cfg.seed,
                                 observation=cfg.observation, reward=cfg.reward)
    from dqjl_marl.envs.parallel import DQJLParallelEnv

    pz = DQJLParallelEnv(params, observation=cfg.observation, reward=cfg.reward,
                         complete_emv=False)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "PettingZoo in TorchRL is tested")
        return _wrapper_class()(
            pz, group_map={GROUP: list(pz.possible_agents)}, categorical_actions=True,
            use_mask=True, done_on_any=False, return_state=True,
        )


def obs_dim(observation: str, K: int) -> int:
    return core.observation.LOCAL_DIM if observation == "local" else core.observation.global_dim(K)


def observation_scales(params: Params, observation: str) -> torch.Tensor:
    """``(D,)`` fixed divisors of a per-agent observation (SI units -> roughly [0, 1])."""
    c = feature_scales(params)  # x, y, v, z, b*, l
    if observation == "global":
        return torch.cat((c.repeat(params.K), torch.ones(params.K)))
    by_kind = {"gap": c[0], "dv": c[2], "z": 1.0}
    own = dict(zip(core.observation.CENTRAL_FEATURES, c.tolist(), strict=True))
    out = []
    for name in core.observation.LOCAL_FEATURES:
        if name in own:
            out.append(float(own[name]))
        elif name == "emv_gap":
            out.append(float(c[0]))
        elif name == "emv_v":
            out.append(float(c[2]))
        else:
            out.append(float(by_kind[name.rsplit("_", 1)[1]]))
    return torch.tensor(out, dtype=torch.float32)


# models ---------------------------------------------------------------------------------------
class Scaled(nn.Module):
    """``net(x / scale)``: the model carries its own input normalisation (as train/networks)."""

    def __init__(self, net: nn.Module, scale: torch.Tensor) -> None:
        super().__init__()
        self.net = net
        self.register_buffer("scale", scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x / self.scale)


class ZeroAbsent(nn.Module):
    """Zero the action values of agents that are not acting (``mask`` False)."""

    def forward(self, action_value: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return action_value * mask.unsqueeze(-1).to(action_value.dtype)


def shared_mlp(cfg: MarlConfig, params: Params, n_out: int, centralized: bool, act) -> nn.Module:
    """TorchRL's ``MultiAgentMLP(share_params=True)`` over the recipe's per-agent observation
    ``(..., K, D) -> (..., K, n_out)``, inputs scaled by :func:`observation_scales`."""
    from torchrl.modules import MultiAgentMLP

    D = obs_dim(cfg.observation, params.K)
    net = MultiAgentMLP(
        n_agent_inputs=D, n_agent_outputs=n_out, n_agents=params.K, centralized=centralized,
        share_params=True, depth=len(cfg.hidden), num_cells=list(cfg.hidden),
        activation_class=act,
    )
    return Scaled(net, observation_scales(params, cfg.observation))


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` ``(..., K)`` over the acting agents (``mask`` ``(..., K)``)."""
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


# Keys of a stored transition (the info dict and logits are left out).
OBS_KEYS = (_k("observation"), _k("action_mask"), _k("mask"), "state")
NEXT_KEYS = (*OBS_KEYS, _k("reward"), _k("done"), _k("terminated"), "reward", "done",
              "terminated")


# A trained MARL run as a core-state policy ---------------------------------------------------
class MarlPolicy(Policy):
    """Greedy decentralized policy of a shared per-agent network over the core State.

    ``policy(state, params)`` builds every slot's observation with
    :mod:`dqjl_marl.core.observation` (``local`` or ``global``, what the PettingZoo env gives each
    agent), runs the shared network ``(B, K, D) -> (B, K, 2)`` (Q-values or actor logits), takes
    the argmax over the yield mask and returns ``(B, K)`` bool instructions (yield = 1).
    """

    def __init__(self, net: nn.Module, observation: str, name: str = "marl") -> None:
        self.net = net.eval()
        self.observation = observation
        self.name = name

    def actions(self, state: core.State, params: Params) -> np.ndarray:
        """``(B, K)`` int64 per-agent actions (0 continue, 1 yield)."""
        if self.observation == "local":
            obs = core.observation.local(state, params)
        else:
            obs = core.observation.global_(state)
        ym = torch.from_numpy(core.observation.yield_mask(state))
        with torch.no_grad():
            out = self.net(torch.from_numpy(np.ascontiguousarray(obs)))
            out = torch.where(ym, out, torch.finfo(out.dtype).min)
            return out.argmax(-1).numpy()

    def reset(self, state: core.State, params: Params, seed: int | None = None) -> None:
        """Stateless."""

    def __call__(self, state: core.State, params: Params) -> np.ndarray:
        can = core.observation.yield_mask(state)[..., 1]
        return (self.actions(state, params) == 1) & can
