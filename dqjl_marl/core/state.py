"""The batched simulator state: every array is ``(B,)`` or ``(B, K)``.

A :class:`State` is treated as immutable: :func:`dqjl_marl.core.dynamics.step` returns a new one
and may share unchanged arrays with the old one, so never write into its arrays in place.
Slots ``>= n`` are padding (``real == False``): zero everywhere, never active.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class State:
    """Batched DQJL state. Units: [m], [m/s], [m/s^2], steps."""

    x: np.ndarray
    """(B, K) float64 front position [m]."""
    lane: np.ndarray
    """(B, K) int8 lane ``y``: 0 is the EMV lane, 1 the curb lane."""
    v: np.ndarray
    """(B, K) float64 speed [m/s]."""
    z: np.ndarray
    """(B, K) bool yield status (absorbing)."""
    b_star: np.ndarray
    """(B, K) float64 comfortable deceleration [m/s^2]."""
    length: np.ndarray
    """(B, K) float64 vehicle length [m]."""
    reaction: np.ndarray
    """(B, K) int32 hidden remaining reaction steps ``r``."""
    real: np.ndarray
    """(B, K) bool slot holds a real vehicle (False: padding)."""
    connected: np.ndarray
    """(B, K) bool the vehicle is connected (V2I): only connected vehicles can be instructed;
    unconnected ones yield by the siren rule (False for padding)."""
    departed: np.ndarray
    """(B, K) bool the vehicle's rear has passed L (it no longer counts)."""
    crashed: np.ndarray
    """(B, K) bool the vehicle has been part of a collision."""
    instructed_at: np.ndarray
    """(B, K) int32 step of the vehicle's yield instruction, -1 if none (the paper's T*)."""
    lost: np.ndarray
    """(B, K) float64 distance lost against driving at ``v_b`` while on the segment [m]."""
    order: np.ndarray
    """(B, K) int64 slots sorted by (lane, x) with inactive slots last (neighbour lookup)."""
    v_b: np.ndarray
    """(B,) float64 background speed [m/s]."""
    t: np.ndarray
    """(B,) int32 steps taken."""
    t_max: np.ndarray
    """(B,) int32 step limit (truncation)."""
    key: np.ndarray
    """(B,) uint64 episode key of the counter-based random streams."""
    emv_x: np.ndarray
    """(B,) float64 EMV front position [m]."""
    emv_v: np.ndarray
    """(B,) float64 EMV speed [m/s]."""
    emv_lead_rear: np.ndarray
    """(B,) float64 rear of the nearest lane-0 vehicle, the EMV's leader [m] (inf if none)."""
    emv_lead_v: np.ndarray
    """(B,) float64 speed of the EMV's leader [m/s] (0 if none)."""
    emv_pass_time: np.ndarray
    """(B,) float64 time the EMV front reached L [s], NaN until then."""
    clear_time: np.ndarray
    """(B,) float64 first time no on-segment vehicle is in lane 0 [s], NaN until then."""
    collided: np.ndarray
    """(B,) bool a collision has happened this episode."""
    ep_return: np.ndarray
    """(B,) float64 sum of rewards so far."""
    terminated: np.ndarray
    """(B,) bool lane 0 cleared, or a collision (with terminate_on_collision)."""
    truncated: np.ndarray
    """(B,) bool step limit reached without termination."""

    # Derived views ------------------------------------------------------------------------
    @property
    def batch_size(self) -> int:
        return self.x.shape[0]

    @property
    def n_slots(self) -> int:
        return self.x.shape[1]

    @property
    def active(self) -> np.ndarray:
        """(B, K) on-segment real vehicles."""
        return self.real & ~self.departed

    @property
    def unconnected(self) -> np.ndarray:
        """(B, K) real vehicles that are not connected (they react to the siren only)."""
        return self.real & ~self.connected

    @property
    def n_vehicles(self) -> np.ndarray:
        """(B,) real vehicles in the episode."""
        return self.real.sum(axis=1)

    @property
    def n_lane0(self) -> np.ndarray:
        """(B,) on-segment vehicles in lane 0 (``N_0``)."""
        return (self.active & (self.lane == 0)).sum(axis=1)

    @property
    def done(self) -> np.ndarray:
        return self.terminated | self.truncated

    def replace(self, **changes: np.ndarray) -> State:
        unknown = changes.keys() - _FIELD_SET
        if unknown:
            raise TypeError(f"unknown State field(s) {sorted(unknown)}; valid: {list(FIELDS)}")
        return _new({**self.__dict__, **changes})


FIELDS = tuple(f.name for f in dataclasses.fields(State))
_FIELD_SET = frozenset(FIELDS)


def _new(fields: dict[str, np.ndarray]) -> State:
    """A :class:`State` from a complete ``{field: array}`` dict, without the frozen dataclass's
    ``__init__`` (one ``object.__setattr__`` per field: ~10x the cost, ~5 us per state, which
    matters for a single env's step)."""
    state = object.__new__(State)
    state.__dict__.update(fields)
    return state


def make_state(**fields: np.ndarray) -> State:
    """``State(**fields)`` for the hot paths (every field must be given, no other)."""
    if fields.keys() != _FIELD_SET:
        raise TypeError(
            f"make_state needs exactly the State fields; missing: "
            f"{sorted(_FIELD_SET - fields.keys())}, unknown: {sorted(fields.keys() - _FIELD_SET)}"
        )
    return _new(fields)


def where(mask: np.ndarray, new: State, old: State) -> State:
    """Row-wise select: rows with ``mask`` (B,) from ``new``, the others from ``old``."""
    out = {}
    for name in FIELDS:
        a, b = getattr(new, name), getattr(old, name)
        m = mask.reshape((-1,) + (1,) * (a.ndim - 1))
        out[name] = np.where(m, a, b)
    return _new(out)


def replace_rows(state: State, rows: np.ndarray, sub: State) -> State:
    """``state`` with batch rows ``rows`` replaced by the rows of ``sub`` (same order).

    The partial reset of batched envs: cheaper than :func:`where` with a full-size ``new`` when
    only a few rows change (one copy and a scatter per field instead of a gather and a select).
    """
    out = {}
    for name in FIELDS:
        a = getattr(state, name).copy()
        a[rows] = getattr(sub, name)
        out[name] = a
    return _new(out)


def take(state: State, rows: np.ndarray | slice | list[int]) -> State:
    """The sub-batch of ``rows``."""
    return _new({name: getattr(state, name)[rows] for name in FIELDS})


def concat(states: list[State]) -> State:
    """Stack batches along the batch axis (all must have the same K)."""
    return _new({name: np.concatenate([getattr(s, name) for s in states]) for name in FIELDS})


def lane_span(road_length: float) -> float:
    """Key distance between lanes in :func:`sort_keys`: more than any position difference."""
    return 4.0 * road_length + 1e3


def sort_keys(x: np.ndarray, lane: np.ndarray, active: np.ndarray, road_length: float):
    """``lane * span + x`` for active slots, ``inf`` for the others (see :func:`sort_order`)."""
    return np.where(active, lane * lane_span(road_length) + x, np.inf)


def sort_order(x: np.ndarray, lane: np.ndarray, active: np.ndarray, road_length: float):
    """Slots sorted by (lane, x) ascending, inactive last: the neighbour-lookup permutation."""
    return sort_keys(x, lane, active, road_length).argsort(axis=1, kind="stable")
