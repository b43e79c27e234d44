"""Episode metrics (docs/model.md §7), defined once and used by every backend (MDP, SUMO, reports).

Per episode:

- ``clear_time`` [s]: first time no on-segment vehicle is in lane 0 (NaN if never).
- ``emv_passing_time`` [s]: EMV front from 0 to L, interpolated within the step. The MDP episode
  ends when lane 0 clears; the EMV's remaining drive is simulated (:func:`rollout_emv`).
- ``collided``: a collision happened.
- ``n_instructed``: vehicles that yielded (received an instruction, or, for an unconnected
  vehicle with ``rho < 1``, reacted to the siren rule): every yield that happened.
- ``return``: sum of rewards.
- ``vehicle_delay`` [s]: mean over the episode's vehicles of the time lost against driving at
  ``v_b`` while on the segment during the episode, ``lost distance / v_b``.
- ``length`` [steps], ``n_vehicles``, ``v_b`` [m/s], ``spacing`` [m/veh], ``terminated``,
  ``truncated``.

Aggregation helpers give means with 95% confidence intervals (Student t) and the paired
percentage reduction of EMV passing time against a baseline (the headline comparison).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from dqjl_marl.core.dynamics import rollout_emv
from dqjl_marl.core.params import Params
from dqjl_marl.core.state import State

METRICS = (
    "clear_time",
    "emv_passing_time",
    "collided",
    "n_instructed",
    "return",
    "vehicle_delay",
    "length",
    "n_vehicles",
    "v_b",
    "spacing",
    "terminated",
    "truncated",
)


def episode_metrics(
    state: State, params: Params, complete_emv: bool = True
) -> dict[str, np.ndarray]:
    """The docs/model.md §7 metrics of every episode in ``state`` (normally at episode end),
    ``(B,)`` each.

    Args:
        complete_emv: simulate the rest of the EMV's drive for ``emv_passing_time``; without it the
            value is NaN until the EMV has reached L inside the episode.
    """
    if complete_emv:
        state = rollout_emv(state, params)
    n = state.real.sum(axis=1)
    delay = (np.maximum(state.lost, 0.0) * state.real).sum(axis=1) / state.v_b / np.maximum(n, 1)
    return {
        "clear_time": state.clear_time.copy(),
        "emv_passing_time": state.emv_pass_time.copy(),
        "collided": state.collided.copy(),
        "n_instructed": ((state.instructed_at >= 0) & state.real).sum(axis=1),
        "return": state.ep_return.copy(),
        "vehicle_delay": delay,
        "length": state.t.astype(np.int64),
        "n_vehicles": n.astype(np.int64),
        "v_b": state.v_b.copy(),
        "spacing": params.road_length / n,
        "terminated": state.terminated.copy(),
        "truncated": state.truncated.copy(),
    }


def row(metrics: dict[str, np.ndarray], i: int) -> dict[str, float | int | bool]:
    """Metrics of episode ``i`` as plain Python values (JSON-safe except NaN)."""
    out: dict[str, float | int | bool] = {}
    for k, v in metrics.items():
        val = v[i].item()
        out[k] = val
    return out


def _t975(df: int) -> float:
    """Two-sided 95% Student-t quantile (table for df <= 4, then the Cornish-Fisher expansion
    to fourth order: error < 5e-4 for df >= 5)."""
    if df <= 0:
        return math.nan
    table = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776}
    if df in table:
        return table[df]
    z = 1.959963984540054
    g1 = (z**3 + z) / 4
    g2 = (5 * z**5 + 16 * z**3 + 3 * z) / 96
    g3 = (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / 384
    g4 = (79 * z**9 + 776 * z**7 + 1482 * z**5 - 1920 * z**3 - 945 * z) / 92160
    return z + g1 / df + g2 / df**2 + g3 / df**3 + g4 / df**4


class MeanCI(NamedTuple):
    """The one statistics record: mean, 95% CI half-width (NaN if undefined) and count.

    A tuple, so ``mean, ci, n = mean_ci(x)`` works; :meth:`as_dict` gives the JSON form every
    result file uses, ``{mean, ci, n}`` (files written before one format existed had ``ci95``
    in run and SUMO files; :func:`dqjl_marl.runs.read_stat` reads both).
    """

    mean: float
    ci: float
    n: int

    def as_dict(self, ci_key: str = "ci") -> dict[str, float | int]:
        return {"mean": self.mean, ci_key: self.ci, "n": self.n}


def mean_ci(values: np.ndarray) -> MeanCI:
    """Mean, 95% CI half-width (Student t) and count of the finite values."""
    a = np.asarray(values, dtype=np.float64)
    a = a[np.isfinite(a)]
    n = a.size
    if n == 0:
        return MeanCI(math.nan, math.nan, 0)
    if n == 1:
        return MeanCI(float(a[0]), math.nan, 1)
    return MeanCI(float(a.mean()), float(_t975(n - 1) * a.std(ddof=1) / math.sqrt(n)), n)


def format_mean_ci(mean: float | None, ci: float | None = None, digits: int = 2,
                   scale: float = 1.0, missing: str = "-", n: int | None = None) -> str:
    """The one mean-and-CI formatter: ``"12.34 ± 0.56"`` (``scale`` first, e.g. 100 for %).

    ``missing`` when the mean is None or not finite; the ``± ci`` part only when the CI is
    finite; ``" (n=N)"`` appended when ``n`` is given.
    """
    if mean is None or not math.isfinite(mean):
        return missing
    text = f"{mean * scale:.{digits}f}"
    if ci is not None and math.isfinite(ci):
        text += f" ± {ci * scale:.{digits}f}"
    return text if n is None else f"{text} (n={n})"


def paired_reduction(baseline: np.ndarray, candidate: np.ndarray) -> tuple[float, float, int]:
    """Percentage reduction of ``candidate`` against ``baseline`` on the same scenarios.

    ``100 * (mean(baseline) - mean(candidate)) / mean(baseline)`` over the pairs where both are
    finite, with a 95% CI from the delta method on the paired differences.
    """
    b = np.asarray(baseline, dtype=np.float64)
    c = np.asarray(candidate, dtype=np.float64)
    ok = np.isfinite(b) & np.isfinite(c)
    b, c = b[ok], c[ok]
    n = b.size
    if n == 0 or b.mean() == 0:
        return math.nan, math.nan, n
    mb, mc = b.mean(), c.mean()
    red = 100.0 * (mb - mc) / mb
    if n == 1:
        return float(red), math.nan, 1
    # r = 1 - mc/mb; gradient of mc/mb w.r.t. (mb, mc) is (-mc/mb^2, 1/mb).
    cov = np.cov(np.stack((b, c)), ddof=1) / n
    grad = np.array([-mc / mb**2, 1.0 / mb])
    se = math.sqrt(max(float(grad @ cov @ grad), 0.0))
    return float(red), float(100.0 * _t975(n - 1) * se), n
