"""The emergency vehicle (docs/model.md §7) and the IDM acceleration shared with ``car_following:
idm``.

The EMV is not part of the paper's MDP state or reward; it is simulated beside it, in lane 0,
following the nearest lane-0 vehicle ahead with IDM, for the metrics and the siren benchmark.
:func:`siren_instructions` is the one definition of the siren rule (docs/model.md §8): the ``siren``
policy applies it to every vehicle, the dynamics to the unconnected ones (``rho < 1``).
"""

from __future__ import annotations

import math

import numpy as np

from dqjl_marl.core.params import Params
from dqjl_marl.core.state import State

_MIN_GAP = 1e-2  # [m] keeps the IDM interaction term finite at (numerically) zero gap
NO_LEADER = 1e12  # [m] gap used when there is no leader: the interaction term vanishes


def idm_acceleration(
    v: np.ndarray,
    v0: np.ndarray | float,
    gap: np.ndarray,
    dv: np.ndarray,
    a: float,
    b: np.ndarray | float,
    s0: float,
    headway: float,
) -> np.ndarray:
    """IDM acceleration [m/s^2] (Treiber et al., delta = 4).

    Args:
        v: own speed; v0: desired speed; gap: bumper-to-bumper gap to the leader
        (:data:`NO_LEADER` or ``inf`` when there is none); dv: ``v - v_leader``;
        a, b, s0, headway: IDM parameters.
    """
    free = 1.0 - (v / v0) ** 4
    # padding slots carry b = 0; the floor keeps them finite (they are masked out anyway)
    s_star = s0 + np.maximum(0.0, v * headway + v * dv / (2.0 * np.sqrt(a * np.maximum(b, 1e-9))))
    inter = s_star / np.maximum(gap, _MIN_GAP)  # inf gap -> 0
    return a * (free - inter * inter)


def lane0_leader(
    x: np.ndarray, v: np.ndarray, length: np.ndarray, lane0: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rear position and speed of the nearest lane-0 vehicle, the EMV's leader (``inf``, 0 if none).

    ``lane0`` is the (B, K) mask of active lane-0 vehicles. Every such vehicle is ahead of the
    EMV: the EMV starts behind all of them, never overtakes, and lane 0 never gains vehicles.
    """
    rear = np.where(lane0, x - length, np.inf)
    idx = rear.argmin(axis=1)
    rows = np.arange(x.shape[0])
    lead_rear = rear[rows, idx]
    return lead_rear, v[rows, idx] * (lead_rear < np.inf)


def lane0_leader_one(
    x: np.ndarray, v: np.ndarray, length: np.ndarray, lane0: np.ndarray
) -> tuple[float, float]:
    """:func:`lane0_leader` of a batch of one (``(1, K)`` arrays) as Python floats, the same
    numbers (``v * (rear < inf)`` is ``v`` or ``+0.0`` for a finite ``v >= 0``)."""
    rear = np.where(lane0[0], x[0] - length[0], np.inf)
    i = int(rear.argmin())
    lead_rear = float(rear[i])
    return lead_rear, (float(v[0, i]) if lead_rear < math.inf else 0.0)


def emv_step(
    params: Params,
    emv_x: np.ndarray,
    emv_v: np.ndarray,
    lead_rear: np.ndarray,
    lead_v: np.ndarray,
    new_lead_rear: np.ndarray,
    new_lead_v: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Advance the EMV one step (explicit Euler, as the vehicles).

    The acceleration comes from the state at the start of the step (``lead_*``); the new front is
    then clamped so it never overlaps the vehicle ahead after the step (``new_lead_*``), and a
    clamped EMV takes that vehicle's speed at most.
    """
    gap = lead_rear - emv_x
    acc = idm_acceleration(
        emv_v,
        params.emv_max_speed,
        gap,
        emv_v - lead_v,
        params.emv_accel,
        params.emv_decel,
        params.emv_min_gap,
        params.emv_headway,
    )
    x_new = emv_x + emv_v * params.dt
    v_new = np.minimum(np.maximum(emv_v + acc * params.dt, 0.0), params.emv_max_speed)
    clamp = x_new > new_lead_rear
    x_new = np.where(clamp, new_lead_rear, x_new)
    v_new = np.where(clamp, np.minimum(v_new, new_lead_v), v_new)
    return x_new, v_new


def emv_step_one(
    params: Params, x: float, v: float, lead_rear: float, lead_v: float,
    new_lead_rear: float, new_lead_v: float,
) -> tuple[float, float]:
    """:func:`emv_step` of a single EMV in Python floats, the same numbers bit for bit.

    Numpy calls on 1-element arrays cost ~0.5 us each; this is ~4x cheaper for a batch of
    one. Every operation is the IEEE arithmetic of :func:`emv_step` and
    :func:`idm_acceleration` in the same order; only the power goes through ``np.power`` (its
    array loop can round differently from Python's ``**``).
    """
    c = emv_constants(params)
    return emv_step_floats(c, x, v, lead_rear, lead_v, new_lead_rear, new_lead_v)


def emv_constants(params: Params) -> tuple[float, ...]:
    """The parameters :func:`emv_step_floats` needs, read once for a loop of EMV steps
    (attribute reads of ``params`` cost about as much as the step's arithmetic)."""
    a = params.emv_accel
    root = 2.0 * math.sqrt(a * max(params.emv_decel, 1e-9))  # as in idm_acceleration
    return params.emv_max_speed, a, params.dt, root, params.emv_min_gap, params.emv_headway


def emv_step_floats(
    c: tuple[float, ...],
    x: float,
    v: float,
    lead_rear: float,
    lead_v: float,
    new_lead_rear: float,
    new_lead_v: float,
) -> tuple[float, float]:
    """:func:`emv_step_one` with the parameters of :func:`emv_constants`."""
    v0, a, dt, root, s0, headway = c
    free = 1.0 - float(_power(v / v0, 4.0))
    s_star = s0 + max(0.0, v * headway + v * (v - lead_v) / root)
    inter = s_star / max(lead_rear - x, _MIN_GAP)
    acc = a * (free - inter * inter)
    x_new = x + v * dt
    v_new = min(max(v + acc * dt, 0.0), v0)
    if x_new > new_lead_rear:
        return new_lead_rear, min(v_new, new_lead_v)
    return x_new, v_new


_power = np.power  # (a module global: one lookup instead of two per EMV step)


def passing_time(
    params: Params, t: np.ndarray, x_old: np.ndarray, x_new: np.ndarray, current: np.ndarray
) -> np.ndarray:
    """EMV passing time [s], interpolated within the step in which its front crosses L."""
    L = params.road_length
    crossed = np.isnan(current) & (x_old < L) & (x_new >= L)
    frac = (L - x_old) / np.maximum(x_new - x_old, 1e-12)
    return np.where(crossed, (t + frac) * params.dt, current)


def siren_instructions(
    state: State, params: Params, siren_range: float | None = None
) -> np.ndarray:
    """``(B, K)`` vehicles the siren rule instructs in this step (docs/model.md §8).

    A vehicle is instructed at the first step in which it is ahead of the EMV (front beyond the
    EMV front), in either lane, with its rear within ``R_s`` of the EMV's front; only
    on-segment vehicles that do not yield yet are returned. ``state`` is the state at the start
    of the step (the one a policy sees).

    Args:
        siren_range: ``R_s`` [m]; ``None`` uses ``params.siren_range``.
    """
    rs = params.siren_range if siren_range is None else siren_range
    emv = state.emv_x[:, None]
    rear_gap = state.x - state.length - emv
    return state.real & ~state.departed & ~state.z & (state.x > emv) & (rear_gap <= rs)


_FREE_ROAD_MAX_STEPS = 1_000_000  # guards a degenerate preset only (see the loop below)


def free_road_passing_time(params: Params, v_b: np.ndarray | float) -> np.ndarray:
    """EMV passing time [s] on an empty segment: the lower bound of every controller.

    The EMV of docs/model.md §7 starting at ``min(v_b, top speed)`` with no lane-0 vehicle
    ahead (IDM's free term only) until its front reaches ``L``, with the same explicit Euler
    steps and the same interpolation within the last step as the metrics: the passing time of a
    scenario without lane-0 vehicles. A sampled scenario starts with at least one (docs/model.md
    §2), so this says how much of the EMV's passing time any controller could save at most.
    """
    v_b = np.atleast_1d(np.asarray(v_b, dtype=np.float64))
    bad = ~(np.isfinite(v_b) & (v_b >= 0))
    if bad.any():
        raise ValueError(f"free_road_passing_time: v_b = {v_b[bad][:3].tolist()} is invalid; "
                         "valid: finite speeds >= 0 m/s")
    x = np.zeros_like(v_b)
    v = np.minimum(v_b, params.emv_max_speed)
    t = np.full_like(v_b, np.nan)
    far = np.full_like(v_b, np.inf)
    zero = np.zeros_like(v_b)
    # on a free road IDM never brakes (1 - (v / v0)^4 >= 0 for v <= v0), so every row crosses
    # L within the steps of a start at rest (under a hundred for the shipped presets)
    for step in range(_FREE_ROAD_MAX_STEPS):
        x_new, v = emv_step(params, x, v, far, zero, far, zero)
        t = passing_time(params, np.float64(step), x, x_new, t)
        x = x_new
        if not np.isnan(t).any():
            return t
    raise ValueError(f"free_road_passing_time: the EMV did not cover L = {params.road_length} m "
                     f"from v_b = {v_b[np.isnan(t)][:3]} m/s")
