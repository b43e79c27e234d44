"""Initial states (docs/model.md §2): random draws, draws at a given cell, and exact scenarios.

All functions are batched: one call builds ``B`` episodes, each from its own 64-bit key
(:mod:`dqjl_marl.core.rng`), so episode ``i`` of a batch equals the same episode built alone.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from dqjl_marl.config import ConfigError, load_yaml
from dqjl_marl.core import rng
from dqjl_marl.core.emv import lane0_leader, lane0_leader_one
from dqjl_marl.core.params import Params
from dqjl_marl.core.state import State, make_state, sort_order

#: Streams of :func:`sample`'s per-episode uniforms (step 0, slot 0): n, v_b, lane-0 coin.
_EPISODE_STREAMS = np.array([rng.N_VEHICLES, rng.SPEED, rng.N_LANE0])
#: Stream and step of its per-slot draws: length, position in lane 0 and 1, b* (attempt 0).
_SLOT_STREAMS = np.array([[rng.LENGTH], [rng.POSITION], [rng.POSITION], [rng.DECEL]])
_SLOT_STEPS = np.array([[0], [0], [1], [0]])

V_B_MAX = 40.0
"""Highest background speed ``v_b`` a scenario may have [m/s] (144 km/h; the paper's range is
2-9 m/s). Above a few tens of m/s ``T_max = ceil(L / (v_b dt))`` shrinks to a handful of steps
and the episode stops meaning anything (``v_b = 1e9`` would be a one-step episode)."""


class ScenarioError(ConfigError):
    """A scenario cannot be built: infeasible, or bad values. The message says which and why."""


def _as_batch(value: Any, batch: int, name: str, dtype: type) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(batch, float(arr))
    if arr.shape != (batch,):
        raise ScenarioError(f"{name} must be a scalar or have shape ({batch},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ScenarioError(f"{name} must be finite, got {value!r}")
    return arr.astype(dtype)


def n_from_spacing(params: Params, spacing: float | np.ndarray) -> np.ndarray:
    """Vehicles for a spacing ``s = L / n`` [m/veh] (both lanes counted), rounded to nearest."""
    s = np.asarray(spacing, dtype=np.float64)
    if np.any(~np.isfinite(s)) or np.any(s <= 0):
        raise ScenarioError(f"spacing must be > 0 m/veh, got {spacing!r}")
    return np.rint(params.road_length / s).astype(np.int64)


def sample(
    params: Params,
    keys: np.ndarray,
    n: int | np.ndarray | None = None,
    v_b: float | np.ndarray | None = None,
    spacing: float | np.ndarray | None = None,
) -> State:
    """Draw ``len(keys)`` scenarios.

    Args:
        params: the scenario family.
        keys: ``(B,)`` uint64 episode keys (:func:`rng.keys_from_seeds` or ``keys_from_generator``).
        n: vehicles per episode (scalar or ``(B,)``); ``None`` draws ``UniformInt[n_min, n_max]``.
        v_b: background speed [m/s]; ``None`` draws ``U[speed_min, speed_max]``.
        spacing: alternative to ``n``: ``L / n`` [m/veh].

    Raises:
        ScenarioError: ``n`` outside ``[1, K]``, ``v_b <= 0``, or a lane with no room (``F < 0``).
    """
    keys = np.asarray(keys, dtype=np.uint64).reshape(-1)
    B, K = keys.shape[0], params.max_vehicles
    if B == 0:
        raise ScenarioError("keys is empty: give at least one episode key")
    if n is not None and spacing is not None:
        raise ScenarioError("give n or spacing, not both")
    if spacing is not None:
        n = n_from_spacing(params, spacing)
    # All of the episode's per-episode and per-slot hashes in two calls (each number depends on
    # its own (key, stream, step, slot) only, so this is the same as one call per draw).
    u_ep = rng.to_uniform(rng.bits(keys[:, None], _EPISODE_STREAMS, 0, 0))
    kk = np.arange(K)[None, :]
    h_slot = rng.bits(keys[:, None, None], _SLOT_STREAMS, _SLOT_STEPS, kk)
    if n is None:
        u = u_ep[:, 0]
        n_arr = params.n_min + np.floor(u * (params.n_max - params.n_min + 1)).astype(np.int64)
    else:
        n_f = _as_batch(n, B, "n", np.float64)
        if np.any(n_f != np.round(n_f)):
            raise ScenarioError(f"n must be an integer, got {n!r}")
        n_arr = n_f.astype(np.int64)
    if np.count_nonzero((n_arr < 1) | (n_arr > K)):  # (cheaper than .any() for one env)
        bad = n_arr[(n_arr < 1) | (n_arr > K)][0]
        raise ScenarioError(f"n = {bad} vehicles is invalid; valid: 1 <= n <= K = {K}")
    if v_b is None:
        vb = params.speed_min + u_ep[:, 1] * (params.speed_max - params.speed_min)
    else:
        vb = _as_batch(v_b, B, "v_b", np.float64)
        if np.count_nonzero(~((vb > 0) & (vb <= V_B_MAX))):  # also NaN
            raise ScenarioError(
                f"v_b = {v_b!r} is invalid; valid: 0 < v_b <= {V_B_MAX:g} m/s"
            )

    # Lane counts: n0 = floor(n/2) or ceil(n/2) with equal probability, at least 1.
    coin = u_ep[:, 2] < 0.5
    n0 = np.where(coin, n_arr // 2, (n_arr + 1) // 2)
    n0 = np.maximum(n0, 1)
    n1 = n_arr - n0

    kcol = keys[:, None]
    real = kk < n_arr[:, None]
    in0 = real & (kk < n0[:, None])
    in1 = real & ~in0
    lane = in1.astype(np.int8)

    # Per-vehicle attributes (slot order is random along each lane, so lengths are too).
    u = rng.to_uniform(h_slot[:, 0])
    length = np.where(real, params.length_min + u * (params.length_max - params.length_min), 0.0)
    b_star = _draw_decel(params, kcol, kk, real, rng.to_normal(h_slot[:, 3]))

    # Positions, per lane: stack vehicles with gaps g0 + spacings of m sorted U(0, F) points.
    g0, L = params.initial_gap, params.road_length
    x = np.zeros((B, K))
    u_pos = rng.to_uniform(h_slot[:, 1:3])
    for in_lane, m, name in ((in0, n0, 0), (in1, n1, 1)):
        lane_len = np.where(in_lane, length, 0.0)
        free = L - lane_len.sum(axis=1) - m * g0
        if np.count_nonzero(free < 0):
            i = int(np.argmax(free < 0))
            raise ScenarioError(
                f"infeasible scenario: lane {name} with {int(m[i])} vehicles (n = {int(n_arr[i])})"
                f" does not fit in L = {L} m with {g0} m gaps (free length {free[i]:.2f} m)"
            )
        # j: index from upstream (0 = upstream-most). Slots run front (q = 0) to back.
        q = kk - n0[:, None] if name else kk
        j = m[:, None] - 1 - q
        upstream_len = np.cumsum(lane_len[:, ::-1], axis=1)[:, ::-1] - lane_len
        pts = np.where(in_lane, u_pos[:, name] * free[:, None], np.inf)
        pts.sort(axis=1)
        # take_along_axis, but ~3x cheaper (slots outside the lane pick any value: masked below)
        u_j = np.take(pts.ravel(), j + (np.arange(B) * K)[:, None], mode="clip")
        rear = (j + 1) * g0 + u_j + upstream_len
        x = np.where(in_lane, rear + length, x)

    v = np.where(real, vb[:, None], 0.0)
    connected = draw_connected(params, keys, real)
    return _initial_state(params, keys, x, lane, v, b_star, length, real, connected, vb)


def draw_connected(params: Params, keys: np.ndarray, real: np.ndarray) -> np.ndarray:
    """``(B, K)`` connectivity: each real vehicle is connected with probability ``params.rho``.

    One uniform per slot from its own stream (:data:`rng.CONNECTED`), so the draw changes no
    other draw of the episode; with ``rho = 1`` nothing is drawn and every real vehicle is
    connected (the paper). Padding slots are never connected.
    """
    if params.rho >= 1.0:
        return real.copy()
    kk = np.arange(real.shape[1])[None, :]
    u = rng.uniform(np.asarray(keys, dtype=np.uint64)[:, None], rng.CONNECTED, 0, kk)
    return real & (u < params.rho)


def _draw_decel(
    params: Params, kcol: np.ndarray, kk: np.ndarray, real: np.ndarray, first: np.ndarray
) -> np.ndarray:
    """``b* ~ N(mean, std)`` redrawn until inside ``[decel_min, decel_max]`` (vectorised).

    ``first``: the standard normals of attempt 0, ``rng.normal(kcol, rng.DECEL, 0, kk)``.
    """
    lo, hi = params.decel_min, params.decel_max
    b = params.decel_mean + params.decel_std * first
    bad = real & ((b < lo) | (b > hi))
    attempt = 0
    while np.count_nonzero(bad):
        attempt += 1
        if attempt > 10_000:  # only reachable with a mean far outside [lo, hi]
            raise ScenarioError(
                f"b* ~ N({params.decel_mean}, {params.decel_std}) almost never lies in "
                f"[{lo}, {hi}]; check decel_mean/decel_std/decel_min/decel_max"
            )
        rows, cols = np.nonzero(bad)
        redraw = params.decel_mean + params.decel_std * rng.normal(
            kcol[rows, 0], rng.DECEL, attempt, cols
        )
        b[rows, cols] = redraw
        bad[rows, cols] = (redraw < lo) | (redraw > hi)
    return np.where(real, b, 0.0)


def _initial_state(
    params: Params,
    keys: np.ndarray,
    x: np.ndarray,
    lane: np.ndarray,
    v: np.ndarray,
    b_star: np.ndarray,
    length: np.ndarray,
    real: np.ndarray,
    connected: np.ndarray,
    v_b: np.ndarray,
) -> State:
    B, K = x.shape
    f = np.zeros((B, K))
    nan = np.full(B, np.nan)
    in0 = real & (lane == 0)
    if B == 1:  # (the same numbers in Python floats, fewer numpy calls)
        lead_rear, lead_v = (np.array([f]) for f in lane0_leader_one(x, v, length, in0))
    else:
        lead_rear, lead_v = lane0_leader(x, v, length, in0)
    return make_state(  # (State(...) without the frozen dataclass's per-field setattr)
        x=x,
        lane=lane.astype(np.int8),
        v=v,
        z=np.zeros((B, K), dtype=bool),
        b_star=b_star,
        length=length,
        reaction=np.zeros((B, K), dtype=np.int32),
        real=real,
        connected=connected & real,
        departed=np.zeros((B, K), dtype=bool),
        crashed=np.zeros((B, K), dtype=bool),
        instructed_at=np.full((B, K), -1, dtype=np.int32),
        lost=f,
        order=sort_order(x, lane, real, params.road_length),
        v_b=v_b.astype(np.float64),
        t=np.zeros(B, dtype=np.int32),
        t_max=params.t_max(v_b),
        key=keys.astype(np.uint64),
        emv_x=np.zeros(B),
        # The EMV starts at v_b but never above its top speed (docs/model.md §7).
        emv_v=np.minimum(v_b.astype(np.float64), params.emv_max_speed),
        emv_lead_rear=lead_rear,
        emv_lead_v=lead_v,
        emv_pass_time=nan,
        clear_time=nan.copy(),
        collided=np.zeros(B, dtype=bool),
        ep_return=np.zeros(B),
        terminated=np.zeros(B, dtype=bool),
        truncated=np.zeros(B, dtype=bool),
    )


# Exact scenarios --------------------------------------------------------------------------------

EXACT_KEYS = ("x", "lane", "length", "b_star", "v_b")
#: Optional exact-scenario keys: ``connected`` (one bool per vehicle; default: drawn with rho).
EXACT_OPTIONAL = ("connected",)


def _check_exact(params: Params, spec: Mapping[str, Any], where: str) -> dict[str, np.ndarray]:
    if not isinstance(spec, Mapping):
        raise ScenarioError(f"{where}: a scenario must be a mapping with keys {EXACT_KEYS}")
    unknown = sorted(set(spec) - set(EXACT_KEYS) - set(EXACT_OPTIONAL))
    missing = [k for k in EXACT_KEYS if k not in spec]
    if unknown:
        raise ScenarioError(
            f"{where}: unknown scenario key(s) {unknown}; valid: {EXACT_KEYS + EXACT_OPTIONAL}"
        )
    if missing:
        raise ScenarioError(f"{where}: missing scenario key(s) {missing}")
    out: dict[str, np.ndarray] = {}
    for name in ("x", "lane", "length", "b_star"):
        vals = spec[name]
        if isinstance(vals, str | bytes) or not isinstance(vals, Sequence | np.ndarray):
            raise ScenarioError(f"{where}: {name!r} must be a list of numbers, got {vals!r}")
        try:
            arr = np.asarray(vals, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ScenarioError(f"{where}: {name!r} must be a list of numbers: {exc}") from None
        if arr.ndim != 1:
            raise ScenarioError(
                f"{where}: {name!r} = {vals!r} is invalid; valid: a flat list of numbers, one per"
                f" vehicle (got a {arr.ndim}-d array)"
            )
        if not np.all(np.isfinite(arr)):
            raise ScenarioError(f"{where}: {name!r} has a NaN or infinite value: {list(vals)}")
        out[name] = arr
    n = len(out["x"])
    for name in ("lane", "length", "b_star"):
        if len(out[name]) != n:
            raise ScenarioError(
                f"{where}: {name!r} has {len(out[name])} entries but 'x' has {n}; they must match"
            )
    if not 1 <= n <= params.max_vehicles:
        raise ScenarioError(f"{where}: {n} vehicles; valid: 1 <= n <= K = {params.max_vehicles}")
    vb = spec["v_b"]
    if (
        isinstance(vb, bool | np.bool_)
        or not isinstance(vb, int | float | np.integer | np.floating)
        or not math.isfinite(vb)
        or not 0 < vb <= V_B_MAX
    ):
        raise ScenarioError(
            f"{where}: 'v_b' = {vb!r} is invalid; valid: a number in (0, {V_B_MAX:g}] m/s"
        )
    vb = float(vb)
    if not np.all(np.isin(out["lane"], (0, 1))):
        raise ScenarioError(f"{where}: 'lane' values must be 0 or 1, got {list(spec['lane'])}")
    for name in ("length", "b_star"):
        if np.any(out[name] <= 0):
            raise ScenarioError(f"{where}: {name!r} values must be > 0, got {list(spec[name])}")
    if np.any(out["x"] < 0):
        raise ScenarioError(f"{where}: 'x' values must be >= 0 m, got {list(spec['x'])}")
    rear = out["x"] - out["length"]
    L = params.road_length
    bad = (rear < 0) | (out["x"] > L)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ScenarioError(
            f"{where}: vehicle {i} (x = {out['x'][i]}, length = {out['length'][i]}) must lie on"
            f" the segment: 0 <= x - length and x <= L = {L} m"
        )
    for ln in (0, 1):
        idx = np.nonzero(out["lane"] == ln)[0]
        idx = idx[np.argsort(out["x"][idx])]
        for a, b in itertools.pairwise(idx):
            if out["x"][a] + params.safety_gap > rear[b]:
                raise ScenarioError(
                    f"{where}: infeasible scenario: vehicles {a} and {b} in lane {ln} overlap"
                    f" (front {out['x'][a]} m + d = {params.safety_gap} m > rear {rear[b]} m)"
                )
    out["v_b"] = np.float64(vb)
    if spec.get("connected") is not None:
        conn = spec["connected"]
        if (
            isinstance(conn, str | bytes)
            or not isinstance(conn, Sequence | np.ndarray)
            or len(conn) != n
            or not all(isinstance(c, bool | np.bool_) for c in conn)
        ):
            raise ScenarioError(
                f"{where}: 'connected' = {conn!r} is invalid; valid: a list of {n} booleans"
                " (true/false, one per vehicle, in the order of 'x')"
            )
        out["connected"] = np.asarray(conn, dtype=bool)
    return out


def exact(
    params: Params,
    scenarios: Mapping[str, Any] | Sequence[Mapping[str, Any]],
    keys: np.ndarray | None = None,
) -> State:
    """States from exact scenarios ``{"x", "lane", "length", "b_star", "v_b"}`` (one or a list),
    each with an optional ``"connected"`` list (one bool per vehicle; by default every vehicle
    is connected with probability ``params.rho``, drawn from its key as in :func:`sample`).

    Vehicles are stored in the canonical slot order (lane 0 front to back, then lane 1 front to
    back), the same order as random draws, so a learned policy sees what it was trained on.
    ``keys`` seed the reaction and braking noise (default: seeds 0, 1, ...).

    Raises:
        ScenarioError: missing/unknown keys, NaN or negative values, wrong lanes, vehicles off the
            segment, or overlapping vehicles; the message names the scenario and vehicle.
    """
    specs = [scenarios] if isinstance(scenarios, Mapping) else list(scenarios)
    if not specs:
        raise ScenarioError("no scenarios given")
    B, K = len(specs), params.max_vehicles
    keys = rng.keys_from_seeds(np.arange(B)) if keys is None else np.asarray(keys, np.uint64)
    if keys.shape != (B,):
        raise ScenarioError(f"keys must have shape ({B},), got {keys.shape}")
    x, length, b_star = np.zeros((B, K)), np.zeros((B, K)), np.zeros((B, K))
    lane = np.zeros((B, K), dtype=np.int8)
    real = np.zeros((B, K), dtype=bool)
    given = np.zeros((B, K), dtype=bool)  # connectivity given by the scenario
    has_given = np.zeros(B, dtype=bool)
    vb = np.zeros(B)
    for i, spec in enumerate(specs):  # input validation, not the hot path
        s = _check_exact(params, spec, f"scenario {i}")
        order = canonical_order(s["x"], s["lane"])
        n = len(order)
        x[i, :n], lane[i, :n] = s["x"][order], s["lane"][order]
        length[i, :n], b_star[i, :n] = s["length"][order], s["b_star"][order]
        real[i, :n] = True
        vb[i] = s["v_b"]
        if "connected" in s:
            given[i, :n], has_given[i] = s["connected"][order], True
    v = np.where(real, vb[:, None], 0.0)
    connected = np.where(has_given[:, None], given, draw_connected(params, keys, real))
    return _initial_state(params, keys, x, lane, v, b_star, length, real, connected, vb)


def canonical_order(x: np.ndarray, lane: np.ndarray) -> np.ndarray:
    """Indices that put vehicles in slot order: lane 0 front to back, then lane 1 front to back."""
    return np.lexsort((-np.asarray(x), np.asarray(lane)))


def to_exact(state: State, row: int = 0) -> dict[str, Any]:
    """The initial-state description of batch row ``row`` as an exact-scenario mapping
    (with its ``connected`` list, so that :func:`exact` rebuilds the same vehicles)."""
    m = state.real[row]
    return {
        "x": state.x[row, m].tolist(),
        "lane": state.lane[row, m].astype(int).tolist(),
        "length": state.length[row, m].tolist(),
        "b_star": state.b_star[row, m].tolist(),
        "v_b": float(state.v_b[row]),
        "connected": state.connected[row, m].astype(bool).tolist(),
    }


def load_scenarios(path: str | Path) -> list[dict[str, Any]]:
    """Exact scenarios from a YAML/JSON file: a mapping, a list, or ``{"scenarios": [...]}``."""
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"scenario file not found: {path}")
    text = path.read_text()
    try:
        data = json.loads(text) if path.suffix == ".json" else load_yaml(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise ScenarioError(f"scenario file {path} cannot be parsed: {exc}") from exc
    if isinstance(data, Mapping) and "scenarios" in data:
        data = data["scenarios"]
    if isinstance(data, Mapping):
        data = [data]
    if not isinstance(data, list) or not data:
        raise ScenarioError(f"scenario file {path} must hold a scenario mapping or a list of them")
    return data


def load_scenario(path: str | Path, index: int = 0, what: str = "scenario index") -> dict[str, Any]:
    """Scenario ``index`` of a scenario file (:func:`load_scenarios`); a bad index is an error
    naming ``what`` (e.g. the CLI option), the file and how many scenarios it holds."""
    specs = load_scenarios(path)
    if not 0 <= index < len(specs):
        raise ScenarioError(f"{what} {index} is invalid; {path} holds {len(specs)} scenario(s)")
    return specs[index]
