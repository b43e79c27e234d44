"""``planner``: a Monte Carlo model-predictive controller over the known stochastic dynamics.

Each step, for every episode of the batch, the planner builds a few *candidate* instruction sets
(:data:`CANDIDATES`). When at least two differ it estimates the value of each by ``n_samples``
rollouts of ``horizon`` steps: the candidate in the first step, then the ``safe_sequential`` rule
(collision-free by construction) as the base policy. It is a one-step policy-improvement
(rollout) controller over that base, re-planned every step, and everything runs as one batch of
the core (``rows x candidates x samples`` replicas step together).

Score of a rollout: the docs/model.md §5 reward summed over the horizon (``-N_0`` per step, the
collision
reward ``-2000`` where a collision happens; ``collision_cost`` replaces the 2000 if given), plus a
tie-breaker of ``emv_weight`` per metre of EMV progress at the horizon (default 1e-3: at most
0.15 on the 150 m road, less than one step of one lane-0 vehicle). Decision rule:

1. Candidates share their random futures (common random numbers: the same fresh keys and
   resampled reaction times for sample ``m`` of every candidate).
2. The winner replaces the base rule's action only if its mean score is higher by ``margin``
   standard errors of the paired per-sample difference (otherwise Monte Carlo noise makes the
   planner delay instructions at random: candidates one step apart are nearly tied).
3. A winner that is not provably safe (``next``, ``next_block``, ``siren``) is re-checked
   against the base with ``verify_samples`` fresh rollouts, its collision probability estimated
   as ``(k + a) / (M + 2a)`` (``a = risk_prior``): with 8 samples a 5% risk goes unseen two times
   in three, and the planner, which decides ~100 times per episode, then collides in a quarter
   of the episodes (measured; see docs/results_eval.md).

Fairness (what a roadside unit can know):

- Rollouts never use the episode's own random streams: each replica gets a fresh key from the
  planner's own Generator (seeded by ``reset(seed=...)``), so reaction times and braking noise in
  the rollouts are fresh draws.
- The remaining reaction steps of vehicles that were instructed but have not started braking are
  hidden; they are resampled. The geometric reaction time is memoryless: given that a vehicle has
  not braked after ``m`` steps, its remaining wait is again ``Geometric(p) - 1`` on {0, 1, ...}.
  What the roadside unit knows of "not started braking" is the option ``belief``:

  - ``speed`` (default): ``z = 1`` with speed still ``>= v_b``. Exact under the paper's constant
    speeds (up to the step in which the reaction ends, resampled as well).
  - ``reported``: each connected vehicle reports when its driver has reacted (its remaining
    reaction is 0); a vehicle still reacting waits again ``Geometric(p)`` on {1, 2, ...}. Needed
    with ``car_following: idm`` (``realistic``): there an instructed vehicle that is still
    reacting is slowed by its leader, ``speed`` takes it for a braking one, the rollouts let it
    brake at once, and the planner collides in 5% of the episodes (docs/results_eval.md).
"""

from __future__ import annotations

import numpy as np

from dqjl_marl.core.dynamics import step
from dqjl_marl.core.params import Params
from dqjl_marl.core.rng import keys_from_generator
from dqjl_marl.core.state import FIELDS, State
from dqjl_marl.policies.rules import Policy, Siren
from dqjl_marl.policies.safe_sequential import _rearmost, safe_instructions

BELIEFS = ("speed", "reported")
CANDIDATES = ("none", "safe", "next", "siren", "next_block", "next1")
"""Candidate instruction sets per step (the planner's default: all but ``siren`` and ``next1``):

- ``none``: nobody;
- ``safe``: what ``safe_sequential`` would do now;
- ``next``: the rearmost lane-0 vehicle that has not been instructed (pipelining pull-overs);
- ``siren``: the siren rule's instructions;
- ``next_block``: ``next`` plus every uninstructed lane-1 vehicle not entirely ahead of it;
- ``next1``: the rearmost uninstructed connected lane-1 vehicle not entirely ahead of ``next``'s
  vehicle (pipelining the lane-1 stops that ``safe`` makes one after the other).
"""


def _candidate(name: str, state: State, params: Params) -> np.ndarray:
    B, K = state.x.shape
    rows = np.arange(B)
    active = state.real & ~state.departed
    free = active & ~state.z
    if name == "none":
        return np.zeros((B, K), dtype=bool)
    if name == "safe":
        return safe_instructions(state, params)
    if name == "siren":
        return Siren()(state, params)
    if name in ("next", "next_block", "next1"):
        # Only connected vehicles can be told (an instruction to another one is a no-op in the
        # core: the siren reaches it), so "the next one" is the rearmost connected one.
        free = free & state.connected
        r, has = _rearmost(free & (state.lane == 0), state.x)
        out = np.zeros((B, K), dtype=bool)
        if name == "next":
            out[rows[has], r[has]] = True
            return out
        # the uninstructed lane-1 vehicles not entirely ahead of it (none where there is no r)
        x_r = np.where(has, state.x[rows, r], -np.inf)[:, None]
        block = free & (state.lane == 1) & (state.x - state.length < x_r + params.safety_gap)
        if name == "next1":
            k, has_k = _rearmost(block, state.x)
            out[rows[has_k], k[has_k]] = True
            return out
        out[rows[has], r[has]] = True
        return out | block
    raise ValueError(f"unknown planner candidate {name!r}; valid: {', '.join(CANDIDATES)}")


def deadlocked(state: State, params: Params) -> np.ndarray:
    """``(B,)`` rows in which the EMV is blocked for good (docs/model.md §7, §15): a lane-0
    vehicle that yields and has stopped, waiting to pull over, has a lane-1 vehicle that yields
    and has stopped within the pull-over's safety gap (``pullover_requires_gap``); neither ever
    moves again, and the EMV never overtakes."""
    active = state.real & ~state.departed
    stopped = active & state.z & (state.v <= 0.0)
    wait = stopped & (state.lane == 0)
    out = np.zeros(state.batch_size, dtype=bool)
    if not np.count_nonzero(wait):
        return out
    rows, cols = np.nonzero(wait)
    xi, li = state.x[rows, cols][:, None], state.length[rows, cols][:, None]
    xj, lj = state.x[rows], state.length[rows]
    wall = stopped[rows] & (state.lane[rows] == 1)
    d = params.safety_gap
    # the pull-over's own check (core.dynamics): intervals closer than d in either order
    close = wall & (xi + d > xj - lj) & (xj + d > xi - li)
    out[rows[close.any(axis=1)]] = True
    return out


def _repeat(state: State, idx: np.ndarray) -> State:
    return State(**{f: getattr(state, f)[idx] for f in FIELDS})


class Planner(Policy):
    """Monte Carlo rollout planner (see the module docstring).

    Args:
        n_samples: rollouts per candidate and decision (``M``).
        horizon: rollout length in steps (the first one plays the candidate).
        candidates: names from :data:`CANDIDATES` (``none`` is always included); on the command
            line ``candidates=none|safe|next``.
        collision_cost: cost of a collision in the score (default: the reward preset's).
        emv_weight: tie-breaker weight per metre of EMV progress.
        risk_prior: pseudo-count ``a`` of the collision-probability estimate of candidates other
            than ``none`` and ``safe``: ``(k + a) / (M + 2a)`` for ``k`` colliding samples out of
            ``M`` (0 gives the plain sample mean, i.e. the expected return of docs/model.md §5).
        verify_samples: when a candidate that is not provably safe wins the first round, it is
            re-checked against the best safe one with this many rollouts and ``risk_prior``
            (0: no second round; then ``risk_prior`` applies to the first round).
        margin: another candidate replaces the base rule's action only when its mean score is
            higher by ``margin`` standard errors of the paired per-sample difference.
        belief: how a vehicle that is instructed but still reacting is recognised: ``speed``
            or ``reported`` (see the module docstring).
        deadlock_cost: cost in the score of a rollout that ends with the EMV blocked for good
            (:func:`deadlocked`; only under ``pullover_requires_gap``). 0 (default): the
            docs/model.md §5 return alone, which charges a deadlock only -1 per stuck lane-0
            vehicle and step.
        seed: seed of the planner's own Generator (``reset(seed=...)`` overrides it).
    """

    name = "planner"

    def __init__(
        self,
        n_samples: int = 8,
        horizon: int = 50,
        candidates: tuple[str, ...] | list[str] | str = ("none", "safe", "next", "next_block"),
        collision_cost: float | None = None,
        emv_weight: float = 1e-3,
        risk_prior: float = 0.5,
        verify_samples: int = 256,
        margin: float = 2.0,
        belief: str = "speed",
        deadlock_cost: float = 0.0,
        seed: int | None = 0,
    ) -> None:
        if int(n_samples) < 1:
            raise ValueError(f"planner n_samples = {n_samples!r} is invalid; valid: >= 1")
        if int(horizon) < 1:
            raise ValueError(f"planner horizon = {horizon!r} is invalid; valid: >= 1 step")
        # A command-line string "none|safe|next" is accepted as well.
        cands = candidates.split("|") if isinstance(candidates, str) else list(candidates)
        for c in cands:
            if c not in CANDIDATES:
                raise ValueError(f"unknown planner candidate {c!r}; valid: {', '.join(CANDIDATES)}")
        if "none" not in cands:
            cands.insert(0, "none")
        self.n_samples = int(n_samples)
        self.horizon = int(horizon)
        self.candidates = tuple(dict.fromkeys(cands))
        self.collision_cost = collision_cost
        self.emv_weight = float(emv_weight)
        if not risk_prior >= 0:
            raise ValueError(f"planner risk_prior = {risk_prior!r} is invalid; valid: >= 0")
        self.risk_prior = float(risk_prior)
        self.verify_samples = int(verify_samples)
        self.margin = float(margin)
        if belief not in BELIEFS:
            raise ValueError(f"planner belief = {belief!r} is invalid; valid: {', '.join(BELIEFS)}")
        self.belief = belief
        if not 0 <= deadlock_cost < np.inf:
            raise ValueError(f"planner deadlock_cost = {deadlock_cost!r} is invalid; valid: >= 0 "
                             "and finite")
        self.deadlock_cost = float(deadlock_cost)
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.decisions = 0
        """Decisions made by rollouts (rows x steps; for compute-per-decision reports)."""
        self.rollout_steps = 0
        self.last_hits: np.ndarray | None = None
        """Collision indicators ``(rows, candidates, samples)`` of the last batch of rollouts
        (read by the research probe scripts/distill_probe.py ``collect_risk``)."""
        self.hit_log: list | None = None
        """``None`` (default), or a list to which every batch of rollouts appends ``(rows,
        cands, hits)``: the planned rows, their candidates ``(C, R, K)`` and :attr:`last_hits`
        (the planner teacher's risk labels, :mod:`dqjl_marl.train.risk_head`)."""

    def reset(self, state: State, params: Params, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(self.seed if seed is None else seed)

    # The observable state with fresh randomness --------------------------------------------
    def _fresh(self, state: State, params: Params, n_cand: int, M: int) -> State:
        """``state`` (rows ordered (row, candidate, sample)) with fresh keys and resampled hidden
        reaction times; the draws are shared by the candidates of a row (common random numbers:
        candidates are compared on the same futures, which removes most of the noise)."""
        B, K = state.x.shape
        R = B // (n_cand * M)
        keys = keys_from_generator(self.rng, R * M).reshape(R, 1, M)
        keys = np.broadcast_to(keys, (R, n_cand, M)).reshape(B)
        if self.belief == "speed":
            still = state.v >= state.v_b[:, None] - 1e-9
        else:  # reported: whether the driver has reacted, never how long is left
            still = state.reaction > 0
        hidden = state.real & ~state.departed & state.z & still
        reaction = np.where(state.z, 0, state.reaction).astype(state.reaction.dtype)
        if hidden.any():
            # remaining wait: Geometric(p) - 1 on {0, 1, ...} (speed), Geometric(p) given > 0
            draw = self.rng.geometric(params.reaction_p, size=(R, 1, M, K))
            draw -= int(self.belief == "speed")
            draw = np.broadcast_to(draw, (R, n_cand, M, K)).reshape(B, K)
            reaction = np.where(hidden, draw, reaction).astype(state.reaction.dtype)
        return state.replace(key=keys, reaction=reaction)

    def __call__(self, state: State, params: Params) -> np.ndarray:
        B = state.batch_size
        cands = np.stack([_candidate(c, state, params) for c in self.candidates])  # (C, B, K)
        C = cands.shape[0]
        # Valid = first occurrence of a distinct instruction set in the row.
        valid = np.ones((C, B), dtype=bool)
        for c in range(1, C):
            same = (cands[c][None] == cands[:c]).all(axis=2)  # (c, B)
            valid[c] = ~same.any(axis=0)
        live = ~state.done
        need = live & (valid.sum(axis=0) >= 2)
        choice = np.zeros(B, dtype=np.int64)
        # Rows with one distinct candidate: it is "none" (index 0).
        if need.any():
            rows = np.nonzero(need)[0]
            choice[rows] = self._plan(state, params, cands[:, rows], valid[:, rows], rows)
        return cands[choice, np.arange(B)]

    def _plan(self, state, params, cands, valid, rows) -> np.ndarray:
        C = cands.shape[0]
        self.decisions += len(rows)
        safe_c = np.array([c in ("none", "safe") for c in self.candidates])
        i_base = self.candidates.index("safe") if "safe" in self.candidates else 0
        a1 = np.zeros(C) if self.verify_samples > 0 else np.where(safe_c, 0.0, self.risk_prior)
        # Stage 1: every distinct candidate, n_samples rollouts each.
        score, samples = self._scores(state, params, cands, rows, self.n_samples, a1)
        score = np.where(valid.T, score, -np.inf)
        choice = score.argmax(axis=1)
        # Keep the base rule's action unless the winner is better by ``margin`` standard errors
        # of the paired difference: Monte Carlo noise would otherwise make the planner delay
        # instructions at random (candidates differing by one step are nearly tied).
        diff = samples[np.arange(len(rows)), choice] - samples[:, i_base]
        se = diff.std(axis=1, ddof=1) / np.sqrt(diff.shape[1]) if diff.shape[1] > 1 else 0.0
        sig = diff.mean(axis=1) > self.margin * se + 1e-9
        choice = np.where(sig, choice, i_base)
        if self.verify_samples <= 0:
            return choice
        # Stage 2: where a candidate that is not provably safe wins, check it against the base
        # with verify_samples rollouts and the smoothed collision estimate (k + a) / (M + 2a).
        risky = ~safe_c[choice]
        if not risky.any():
            return choice
        sel = np.nonzero(risky)[0]
        pair = np.stack([np.full(sel.size, i_base), choice[sel]])  # (2, S)
        cands2 = cands[pair, sel[None, :]]  # (2, S, K)
        score2, _ = self._scores(
            state, params, cands2, rows[sel], self.verify_samples, np.array([0.0, self.risk_prior])
        )
        out = choice.copy()
        out[sel] = np.where(score2[:, 1] > score2[:, 0], choice[sel], i_base)
        return out

    def collision_hits(self, state: State, params: Params, rows: np.ndarray,
                       instructions: np.ndarray, samples: int) -> np.ndarray:
        """``(S, samples)`` bool: whether each of ``samples`` rollouts of ``state`` row
        ``rows[i]`` that first applies ``instructions[i]`` ``(S, K)`` and then follows
        ``safe_sequential`` for the rest of the horizon collides (the rollouts the planner
        scores a candidate with, drawn from :attr:`rng`; ``rows`` may repeat). Not logged in
        :attr:`hit_log`."""
        log, self.hit_log = self.hit_log, None
        try:
            self._scores(state, params, instructions[None], np.asarray(rows), int(samples),
                         np.zeros(1))
        finally:
            self.hit_log = log
        return self.last_hits[:, 0]

    def _scores(self, state, params, cands, rows, M, prior) -> np.ndarray:
        """``(R, C)`` mean rollout scores of the candidates ``cands`` ``(C, R, K)``."""
        C, R, K = cands.shape
        # Replica order: (row, candidate, sample).
        rep_rows = np.repeat(rows, C * M)
        sim = self._fresh(_repeat(state, rep_rows), params, C, M)
        first = np.repeat(cands.transpose(1, 0, 2), M, axis=1).reshape(R * C * M, K)
        cost = params.collision_reward if self.collision_cost is None else -self.collision_cost
        sim, res = step(sim, first, params)
        hit = res.collision.copy()
        lane0 = res.components["lane0"].copy()
        n = 1
        for _ in range(self.horizon - 1):
            if sim.done.all():
                break
            sim, res = step(sim, safe_instructions(sim, params), params)
            hit |= res.collision
            lane0 += res.components["lane0"]
            n += 1
        self.rollout_steps += n * R * C * M
        emv = np.minimum(sim.emv_x, params.road_length)
        if self.deadlock_cost > 0 and params.pullover_requires_gap:
            lane0 = lane0 - self.deadlock_cost * (deadlocked(sim, params) & ~hit)
        # Lane-0 part of the return (frozen after a collision) + the collision cost at the
        # estimated collision probability.
        base = (lane0 + self.emv_weight * emv).reshape(R, C, M).mean(axis=2)
        self.last_hits = hit.reshape(R, C, M)
        if self.hit_log is not None:
            self.hit_log.append((rows, cands, self.last_hits))
        k = self.last_hits.sum(axis=2)
        a = np.asarray(prior, dtype=float)[None, :]
        score = base + cost * (k + a) / (M + 2 * a)
        per_sample = (lane0 + self.emv_weight * emv + cost * hit).reshape(R, C, M)
        return score, per_sample
