"""Safety shield: an action filter that wraps any policy and masks risky instructions.

Two modes (``make_shield("rule")``, ``make_shield("rollout:0.05")``):

- ``rule``: conservative and exact: an instruction passes only if the collision-free
  ``safe_sequential`` rule would give it now (:func:`safe_instructions`); everything else is
  masked. Starting from a scenario of docs/model.md §2, a shielded policy then never collides (the
  invariant of :mod:`dqjl_marl.policies.safe_sequential` holds), but it can only choose *when* to
  give the safe instructions, never anything bolder.
- ``rollout:THRESHOLD``: the proposed instruction set of each episode is tried in ``n_samples``
  Monte Carlo rollouts of ``horizon`` steps (fresh keys from the shield's own Generator, hidden
  reaction times resampled, exactly like the planner; ``safe_sequential`` after the first step).
  If the estimated collision probability exceeds ``THRESHOLD`` (or the Laplace-smoothed estimate
  with ``risk_prior``), the proposal is masked down to its part that the ``rule`` shield accepts.

Either way the shield never lets a masked instruction through: the output is always a subset of
the proposal, and of ``safe_instructions`` wherever the proposal was judged risky. ``masked``
counts masked instructions, ``checked`` the proposals that were tested.
"""

from __future__ import annotations

import numpy as np

from dqjl_marl.core.dynamics import step
from dqjl_marl.core.params import Params
from dqjl_marl.core.rng import keys_from_generator
from dqjl_marl.core.state import FIELDS, State
from dqjl_marl.policies.rules import Policy
from dqjl_marl.policies.safe_sequential import safe_instructions


class Shield(Policy):
    """Wrap ``inner`` and mask its risky instructions.

    Args:
        inner: the policy to filter.
        mode: ``"rule"`` or ``"rollout"``.
        threshold: largest accepted collision probability (``rollout``).
        n_samples: rollouts per proposal (``rollout``).
        horizon: rollout length in steps (``rollout``).
        risk_prior: pseudo-count added to the collision count (``(k + a) / (M + 2a)``; 0 = raw).
        seed: seed of the shield's own Generator.
    """

    def __init__(
        self,
        inner: Policy,
        mode: str = "rollout",
        threshold: float = 0.05,
        n_samples: int = 16,
        horizon: int = 40,
        risk_prior: float = 0.0,
        seed: int | None = 0,
    ) -> None:
        if mode not in ("rule", "rollout"):
            raise ValueError(f"shield mode {mode!r} is invalid; valid: rule, rollout")
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"shield threshold = {threshold!r} is invalid; valid: [0, 1]")
        if int(n_samples) < 1 or int(horizon) < 1:
            raise ValueError(
                f"shield n_samples = {n_samples!r}, horizon = {horizon!r}: both must be >= 1"
            )
        self.inner = inner
        self.mode = mode
        self.threshold = float(threshold)
        self.n_samples = int(n_samples)
        self.horizon = int(horizon)
        self.risk_prior = float(risk_prior)
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.name = f"{getattr(inner, 'name', 'policy')}+shield_{mode}"
        if mode == "rollout":
            self.name += f"_{threshold:g}"
        self.masked = 0
        self.checked = 0

    def reset(self, state: State, params: Params, seed: int | None = None) -> None:
        self.inner.reset(state, params, seed=seed)
        self.rng = np.random.default_rng(self.seed if seed is None else seed + 7919)

    def __call__(self, state: State, params: Params) -> np.ndarray:
        proposal = np.asarray(self.inner(state, params), dtype=bool)
        proposal = proposal & state.real & ~state.departed & ~state.z & ~state.done[:, None]
        safe = safe_instructions(state, params)
        if self.mode == "rule":
            risky = (proposal & ~safe).any(axis=1)
        else:
            todo = (proposal & ~safe).any(axis=1)
            risky = np.zeros(state.batch_size, dtype=bool)
            if todo.any():
                rows = np.nonzero(todo)[0]
                risky[rows] = self.collision_probability(state, params, proposal, rows) > (
                    self.threshold
                )
        out = np.where(risky[:, None], proposal & safe, proposal)
        self.masked += int((proposal & ~out).sum())
        return out

    def collision_probability(
        self, state: State, params: Params, proposal: np.ndarray, rows: np.ndarray
    ) -> np.ndarray:
        """Estimated probability (per row of ``rows``) that playing ``proposal`` now and
        ``safe_sequential`` afterwards collides within the horizon."""
        M = self.n_samples
        rep = np.repeat(rows, M)
        sim = State(**{f: getattr(state, f)[rep] for f in FIELDS})
        hidden = sim.real & ~sim.departed & sim.z & (sim.v >= sim.v_b[:, None] - 1e-9)
        reaction = np.where(sim.z, 0, sim.reaction).astype(sim.reaction.dtype)
        draw = self.rng.geometric(params.reaction_p, size=reaction.shape) - 1
        reaction = np.where(hidden, draw, reaction).astype(sim.reaction.dtype)
        sim = sim.replace(key=keys_from_generator(self.rng, rep.size), reaction=reaction)
        sim, res = step(sim, proposal[rep], params)
        hit = res.collision.copy()
        for _ in range(self.horizon - 1):
            if sim.done.all():
                break
            sim, res = step(sim, safe_instructions(sim, params), params)
            hit |= res.collision
        self.checked += rows.size
        k = hit.reshape(rows.size, M).sum(axis=1)
        a = self.risk_prior
        return (k + a) / (M + 2 * a)


def make_shield(inner: Policy, spec: str) -> Shield:
    """A shield from a command-line spec: ``rule``, ``rollout`` or ``rollout:THRESHOLD``
    optionally followed by ``,key=value`` options (``rollout:0.05,n_samples=32``)."""
    from dqjl_marl.config import parse_value

    head, _, rest = spec.partition(",")
    mode, _, thr = head.partition(":")
    kwargs: dict = {}
    if thr:
        try:
            kwargs["threshold"] = float(thr)
        except ValueError:
            raise ValueError(
                f"shield threshold {thr!r} in {spec!r} is not a number; e.g. rollout:0.05"
            ) from None
    for item in filter(None, rest.split(",")):
        key, sep, val = item.partition("=")
        if not sep or key not in ("n_samples", "horizon", "risk_prior", "seed"):
            raise ValueError(
                f"shield option {item!r} in {spec!r} is invalid; valid: n_samples=, horizon=,"
                " risk_prior=, seed="
            )
        kwargs[key] = parse_value(val)
    if mode not in ("rule", "rollout"):
        raise ValueError(f"shield {spec!r} is invalid; valid: rule, rollout, rollout:THRESHOLD")
    return Shield(inner, mode=mode, **kwargs)
