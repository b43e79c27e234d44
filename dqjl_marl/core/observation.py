"""The one place that defines observation features, their order, shapes and masks (SPEC 6).

Centralized (the paper's): ``(B, K, 6)`` float32 rows ``[x, y, v, z, b*, l]`` in SI units; rows of
padding slots and departed vehicles are zero. Action mask ``(B, K + 1)``: a slot is selectable
while it holds an on-segment vehicle with ``z = 0``; index ``K`` (instruct nobody) always is.

Multi-agent local: ``(B, K, 20)`` float32, one row per slot (see :data:`LOCAL_FEATURES`).
Multi-agent global: ``(B, K, 7K)``: the flattened centralized matrix plus a one-hot slot index.
Networks normalise inside the model; the env hands out raw SI values.
"""

from __future__ import annotations

import numpy as np

from dqjl_marl.core.params import Params
from dqjl_marl.core.state import State, lane_span

CENTRAL_FEATURES = ("x", "y", "v", "z", "b_star", "length")

_NEIGHBOURS = ("lead0", "follow0", "lead1", "follow1")
LOCAL_FEATURES = (
    *CENTRAL_FEATURES,
    *(f"{n}_{q}" for n in _NEIGHBOURS for q in ("gap", "dv", "z")),
    "emv_gap",
    "emv_v",
)
"""Own row; for the leader and follower in lane 0 and in lane 1: the bumper gap [m] (``L`` when
there is none), their speed minus own speed [m/s] (0 when none) and their ``z``; the EMV's gap to
the vehicle's rear (negative once the EMV front is past it) [m] and the EMV speed [m/s]."""


def central(state: State) -> np.ndarray:
    """``(B, K, 6)`` float32 centralized observation."""
    act = state.real & ~state.departed
    obs = np.empty((*state.x.shape, 6), dtype=np.float32)
    # Column by column into one float32 array: ~1.7x faster than stack + astype.
    for j, col in enumerate((state.x, state.lane, state.v, state.z, state.b_star, state.length)):
        np.multiply(col, act, out=obs[..., j], casting="unsafe")
    return obs


def action_mask(state: State) -> np.ndarray:
    """``(B, K + 1)`` bool centralized action mask (last entry: instruct nobody, always True)."""
    B, K = state.x.shape
    mask = np.ones((B, K + 1), dtype=bool)
    mask[:, :K] = state.real & ~state.departed & ~state.z
    return mask


def yield_mask(state: State) -> np.ndarray:
    """``(B, K, 2)`` bool per-agent mask over {0 continue, 1 yield}: yield only while it can."""
    can = state.real & ~state.departed & ~state.z
    return np.stack((np.ones_like(can), can), axis=-1)


def local(state: State, params: Params) -> np.ndarray:
    """``(B, K, 20)`` float32 local observations (features :data:`LOCAL_FEATURES`).

    Rows of padding slots are zero. A departed vehicle still gets its own row (its final
    observation) with neighbours taken among the vehicles still on the segment.

    Neighbours come from one ``searchsorted`` over the ``(lane, x)``-sorted slots of the whole
    batch (``state.order``), not from a ``(B, K, K)`` comparison: the leader in lane ``l`` is the
    first active vehicle at or ahead of ``x`` in that lane (the own lane excludes the vehicle
    itself), the follower the last one behind.
    """
    x, ln, v, z, length = state.x, state.lane, state.v, state.z, state.length
    B, K = x.shape
    L = params.road_length
    span = lane_span(L)  # as in state.sort_keys
    rows = np.arange(B)[:, None]
    order = state.order
    act_s = state.active[rows, order]
    lane_s = ln[rows, order]
    key_s = np.where(act_s, lane_s * span + x[rows, order], 2.0 * span)
    offset = (np.arange(B) * (4.0 * span))[:, None]
    flat = (key_s + offset).ravel()
    xs, ls = x[rows, order].ravel(), length[rows, order].ravel()
    vs, zs = v[rows, order].ravel(), z[rows, order].ravel()
    act_f, lane_f = act_s.ravel(), lane_s.ravel()
    lo, hi = (np.arange(B) * K)[:, None], (np.arange(B) * K + K)[:, None]

    out = np.zeros((B, K, LOCAL_DIM), dtype=np.float32)
    out[..., :CENTRAL_DIM] = central_rows(state)
    col = CENTRAL_DIM
    for lane in (0, 1):
        q = (lane * span + x + offset).ravel()
        own = (ln == lane).ravel()
        # leader: first key > q in the own lane (skips the vehicle itself), >= q in the other
        lead = np.where(
            own, np.searchsorted(flat, q, side="right"), np.searchsorted(flat, q, side="left")
        ).reshape(B, K)
        follow = np.searchsorted(flat, q, side="left").reshape(B, K) - 1
        for pos, is_lead in ((lead, True), (follow, False)):
            inside = (pos >= lo) & (pos < hi)
            p = np.clip(pos, 0, B * K - 1)
            found = inside & act_f[p] & (lane_f[p] == lane)
            gap = (xs[p] - ls[p] - x) if is_lead else (x - length - xs[p])
            out[..., col] = np.where(found, gap, L)
            out[..., col + 1] = np.where(found, vs[p] - v, 0.0)
            out[..., col + 2] = found & zs[p]
            col += 3
    out[..., col] = x - length - state.emv_x[:, None]
    out[..., col + 1] = state.emv_v[:, None]
    out *= state.real[..., None]
    return out


def central_rows(state: State) -> np.ndarray:
    """``(B, K, 6)`` own rows ``[x, y, v, z, b*, l]`` of every real vehicle, departed included."""
    return np.stack(
        (state.x, state.lane, state.v, state.z, state.b_star, state.length), axis=-1
    ) * state.real[..., None]


def global_(state: State) -> np.ndarray:
    """``(B, K, 7K)`` float32: the flattened centralized matrix plus a one-hot slot index."""
    B, K = state.x.shape
    flat = central(state).reshape(B, 1, K * 6)
    eye = np.broadcast_to(np.eye(K, dtype=np.float32)[None], (B, K, K))
    return np.concatenate((np.broadcast_to(flat, (B, K, K * 6)), eye), axis=-1)


LOCAL_DIM = len(LOCAL_FEATURES)
CENTRAL_DIM = len(CENTRAL_FEATURES)


def global_dim(K: int) -> int:
    return 7 * K
