"""The systems compared in SUMO (docs/model.md §11), as controllers of :func:`harness.run_episode`.

- ``none``: nobody is instructed (the EMV follows the traffic).
- ``siren``: the paper's benchmark (docs/model.md §8) on the live SUMO state: a vehicle ahead
  of the EMV, in either lane, with its rear within ``R_s`` of the EMV's front is instructed (it
  is the core's :class:`~dqjl_marl.policies.Siren` rule applied to the SUMO state).
- ``rl_replay``: the paper's method. The policy is rolled out in the MDP on the same scenario
  (``policies.rollout``); the yield time indicator ``T* = final_state.instructed_at`` is replayed
  open loop in SUMO (vehicle ``k`` is instructed at step ``T*_k``).
- ``rl_closed_loop``: the policy is asked every step on the live SUMO state, converted into a
  core state (as a roadside unit would see it), so ``core.observation`` gives it what the MDP
  would.
- ``bluelight``: SUMO's own rescue-lane model (``device.bluelight`` on the EMV, sublane model,
  reaction distance ``R_s``, reaction probability ``1 / reaction_mean`` per second, i.e. a mean
  reaction time of 2.3 s as in the MDP); no instructions from outside.

The RL systems are handed a :class:`~dqjl_marl.policies.Policy` (or a rule's registry name,
``siren``, ``all_now``, ...). A trained run folder is resolved by the caller with
:func:`dqjl_marl.train.resolve.resolve_policy`: this package sits below ``train`` and never
imports it.
"""

from __future__ import annotations

import numpy as np

from dqjl_marl.core.params import Params
from dqjl_marl.core.state import State
from dqjl_marl.policies import Policy, Siren, make_policy, rollout
from dqjl_marl.policies.rules import REGISTRY
from dqjl_marl.sumo.harness import Controller

SYSTEMS = ("none", "siren", "rl_replay", "rl_closed_loop", "bluelight")
RL_SYSTEMS = ("rl_replay", "rl_closed_loop")


class NoneSystem(Controller):
    """Nobody is instructed."""

    name = "none"

    def instruct(self, t: int, live: State | None, params: Params) -> np.ndarray:
        return np.zeros(params.max_vehicles, dtype=bool)


class ClosedLoop(Controller):
    """A core policy asked every step on the live SUMO state (``siren``, ``rl_closed_loop``)."""

    needs_state = True

    def __init__(self, policy: Policy, name: str = "rl_closed_loop") -> None:
        self.policy = policy
        self.name = name

    def reset(self, state: State, params: Params) -> None:
        self.policy.reset(state, params)

    def instruct(self, t: int, live: State | None, params: Params) -> np.ndarray:
        assert live is not None
        return np.asarray(self.policy(live, params))[0]


class Replay(Controller):
    """``T*`` from the MDP rollout of ``policy`` on the same scenario, replayed open loop."""

    name = "rl_replay"

    def __init__(self, policy: Policy | None, t_star: np.ndarray | None = None,
                 mdp_metrics: dict[str, float] | None = None) -> None:
        if policy is None and t_star is None:
            raise ValueError("rl_replay needs a policy or a precomputed T*")
        self.policy = policy
        self.given = None if t_star is None else np.asarray(t_star, dtype=np.int32)
        self.t_star = np.zeros(0, dtype=np.int32)
        self.mdp_metrics: dict[str, float] = dict(mdp_metrics or {})

    def reset(self, state: State, params: Params) -> None:
        if self.given is not None:  # T* from a batched MDP rollout done beforehand
            self.t_star = np.full(state.n_slots, -1, dtype=np.int32)
            self.t_star[: self.given.size] = self.given
            return
        final, metrics, _ = rollout(params, self.policy, state)
        self.t_star = final.instructed_at[0].copy()
        self.mdp_metrics = {k: float(v[0]) for k, v in metrics.items()}

    def instruct(self, t: int, live: State | None, params: Params) -> np.ndarray:
        return self.t_star == t


class Bluelight(Controller):
    """SUMO's ``device.bluelight`` (rescue lane) on the EMV; no instructions."""

    name = "bluelight"
    bluelight = True

    def instruct(self, t: int, live: State | None, params: Params) -> np.ndarray:
        return np.zeros(params.max_vehicles, dtype=bool)


def _as_policy(policy: str | Policy | None) -> Policy:
    """``policy`` itself, or the rule of a registry name.

    Raises:
        ValueError: no policy, or a name that is not registered (run folders are resolved by
            the caller with :func:`dqjl_marl.train.resolve.resolve_policy`).
    """
    if isinstance(policy, Policy):
        return policy
    if policy is None:
        raise ValueError("the RL systems need a policy: a registry name or a Policy object")
    text = str(policy)
    if text in REGISTRY:
        return make_policy(text)
    raise ValueError(
        f"policy {text!r} is neither a registered policy ({', '.join(sorted(REGISTRY))}) "
        "nor a Policy object; resolve a trained run folder with "
        "dqjl_marl.train.resolve.resolve_policy"
    )


def make_system(
    name: str, policy: str | Policy | None = None, t_star: np.ndarray | None = None
) -> Controller:
    """The controller of system ``name`` (see :data:`SYSTEMS`); RL systems need ``policy``.

    ``t_star`` (``rl_replay`` only): the yield time indicator of the scenario's slots, already
    computed by an MDP rollout (e.g. batched over a whole suite); then ``policy`` is not used.
    """
    if name == "none":
        return NoneSystem()
    if name == "siren":
        return ClosedLoop(Siren(), name="siren")
    if name == "rl_replay":
        if t_star is not None:
            return Replay(None, t_star=t_star)
        return Replay(_as_policy(policy))
    if name == "rl_closed_loop":
        return ClosedLoop(_as_policy(policy), name="rl_closed_loop")
    if name == "bluelight":
        return Bluelight()
    raise ValueError(f"unknown SUMO system {name!r}; valid: {', '.join(SYSTEMS)}")
