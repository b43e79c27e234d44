"""The one place that defines observation features, their order, shapes and masks (docs/model.md
§6).

Centralized (the paper's): ``(B, K, 6)`` float32 rows ``[x, y, v, z, b*, l]`` in SI units; rows of
padding slots and departed vehicles are zero. Action mask ``(B, K + 1)``: a slot is selectable
while it holds a connected on-segment vehicle with ``z = 0``; index ``K`` (instruct nobody)
always is. Unconnected vehicles (``rho < 1``) are observed like the others but never selectable.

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
    cols = (state.x, state.lane, state.v, state.z, state.b_star, state.length)
    if act.size <= 1024:
        # small batches: plain copies and one masking product are the fewest numpy calls
        for j, col in enumerate(cols):
            obs[..., j] = col
        obs *= act[..., None]
    else:
        # Column by column into one float32 array: ~1.7x faster than stack + astype.
        for j, col in enumerate(cols):
            np.multiply(col, act, out=obs[..., j], casting="unsafe")
    return obs


REPORTED_FEATURES = (*CENTRAL_FEATURES, "reacted")
"""The learners' optional ``observation: reported`` (docs/model.md §6): the centralized row plus
the flag a connected vehicle reports once its driver has reacted to an instruction (1: it brakes
now; 0: not instructed, or instructed and still reacting). It is what the planner's
``belief=reported`` knows; never how long a reaction has left."""


def reacted(state: State) -> np.ndarray:
    """``(B, K)`` bool: connected on-segment vehicles that yield and whose reaction is over (they
    brake). An unconnected vehicle (``rho < 1``) reports nothing: 0."""
    return state.real & state.connected & ~state.departed & state.z & (state.reaction == 0)


def central_reported(state: State) -> np.ndarray:
    """``(B, K, 7)`` float32: :func:`central` and the :func:`reacted` flag as a last column."""
    obs = np.empty((*state.x.shape, len(REPORTED_FEATURES)), dtype=np.float32)
    obs[..., :CENTRAL_DIM] = central(state)
    obs[..., CENTRAL_DIM] = reacted(state)
    return obs


LEARNER_OBSERVATIONS = {"central": (central, CENTRAL_FEATURES),
                        "reported": (central_reported, REPORTED_FEATURES)}
"""The centralized learners' observations: ``name -> (function of the state, features)``."""


def learner_observation(name: str):
    """``(function, n_features)`` of the centralized learner observation ``name``."""
    if name not in LEARNER_OBSERVATIONS:
        raise ValueError(f"observation {name!r} is invalid; valid: "
                         f"{', '.join(LEARNER_OBSERVATIONS)}")
    fn, feats = LEARNER_OBSERVATIONS[name]
    return fn, len(feats)


def action_mask(state: State) -> np.ndarray:
    """``(B, K + 1)`` bool centralized action mask (last entry: instruct nobody, always True):
    slot ``i`` while it holds a connected on-segment vehicle that does not yield yet."""
    B, K = state.x.shape
    mask = np.ones((B, K + 1), dtype=bool)
    mask[:, :K] = instructable(state)
    return mask


def instructable(state: State) -> np.ndarray:
    """``(B, K)`` vehicles a controller can instruct now: connected, on the segment, ``z = 0``."""
    return state.real & state.connected & ~state.departed & ~state.z


def yield_mask(state: State) -> np.ndarray:
    """``(B, K, 2)`` bool per-agent mask over {0 continue, 1 yield}: yield only while it can
    (connected, on the segment, not yielding yet)."""
    can = instructable(state)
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
    if state.x.shape[0] > 1:
        return _local_many(state, params)
    x, ln, v, z, length = state.x, state.lane, state.v, state.z, state.length
    B, K = x.shape
    L = params.road_length
    span = lane_span(L)  # as in state.sort_keys
    # slots in sorted order, as flat indices into the (B * K) arrays (1-d np.take is cheaper
    # than 2-d fancy indexing)
    # (the array methods skip np.take's Python wrapper, ~0.5 us a call; for one env the row
    # offsets are 0 and the bounds 0 and K: adding +0.0 changes no comparison, so they go)
    one = B == 1
    sorted_at = state.order.ravel() if one else (state.order + (np.arange(B) * K)[:, None]).ravel()
    act_f = (state.real & ~state.departed).ravel().take(sorted_at)
    lane_f = ln.ravel().take(sorted_at)
    xs, ls = x.ravel().take(sorted_at), length.ravel().take(sorted_at)
    vs, zs = v.ravel().take(sorted_at), z.ravel().take(sorted_at)
    flat = np.where(act_f, lane_f * span + xs, 2.0 * span)
    if one:
        offset, lo, hi = 0.0, 0, K
    else:
        offset = (np.arange(B) * (4.0 * span))[:, None]
        flat += offset.repeat(K, axis=1).ravel()
        lo, hi = (np.arange(B) * K)[:, None], (np.arange(B) * K + K)[:, None]

    out = np.zeros((B, K, LOCAL_DIM), dtype=np.float32)
    for j, c in enumerate((x, ln, v, z, state.b_star, length)):
        out[..., j] = c  # own row (padding rows are zeroed at the end)
    leads, follows = [], []
    for lane in (0, 1):
        q = (lane * span + x + offset).ravel() if not one else (lane * span + x).ravel()
        left = np.searchsorted(flat, q, side="left").reshape(B, K)
        # leader: first key > q in the own lane (skips the vehicle itself), >= q in the other
        own = ln == lane
        leads.append(np.where(own, np.searchsorted(flat, q, side="right").reshape(B, K), left))
        follows.append(left - 1)
    # Both lanes' leaders at once, then both followers, as (lane, B, K) arrays (half the numpy
    # calls of one lane at a time); ``nb`` views the 12 neighbour columns as (B, K, lane,
    # leader/follower, feature).
    nb = out[..., CENTRAL_DIM : CENTRAL_DIM + 12].reshape(B, K, 2, 2, 3)
    for which, pos in enumerate((np.stack(leads), np.stack(follows))):
        inside = (pos >= lo) & (pos < hi)
        p = np.minimum(np.maximum(pos, 0), B * K - 1)  # np.clip, without its overhead
        found = inside & act_f[p] & (lane_f[p] == _LANES)
        gap = (xs[p] - ls[p] - x) if which == 0 else (x - length - xs[p])
        nb[..., which, 0] = np.where(found, gap, L).transpose(1, 2, 0)
        nb[..., which, 1] = np.where(found, vs[p] - v, 0.0).transpose(1, 2, 0)
        nb[..., which, 2] = (found & zs[p]).transpose(1, 2, 0)
    col = CENTRAL_DIM + 12
    out[..., col] = x - length - state.emv_x[:, None]
    out[..., col + 1] = state.emv_v[:, None]
    out *= state.real[..., None]
    return out


def _local_many(state: State, params: Params) -> np.ndarray:
    """:func:`local` for ``B > 1``: the same numbers with one ``searchsorted`` instead of four.

    An on-segment vehicle's own-lane neighbours are next to it in the sorted key array: its
    ``left`` / ``right`` search positions are the first / one past the last position of the
    run of keys equal to its own (its own position and the next one, unless vehicles overlap
    exactly after a collision; the runs are then found by two accumulations). Only departed
    vehicles (whose key is not in the array) search their own lane; every vehicle searches the
    other lane (``left`` only). Neighbour attributes are gathered from 1-d arrays with
    ``take``. ``tests/core/test_fast_paths.py`` checks this path against the single-env one
    (:func:`local` at ``B = 1``), row by row and bit for bit.
    """
    x, ln, v, z, length = state.x, state.lane, state.v, state.z, state.length
    B, K = x.shape
    N = B * K
    L = params.road_length
    span = lane_span(L)
    lo = (np.arange(B) * K)[:, None]
    sorted_at = (state.order + lo).ravel()
    act_f = (state.real & ~state.departed).ravel().take(sorted_at)
    lane_f = ln.ravel().take(sorted_at)
    xs = x.ravel().take(sorted_at)
    offset = (np.arange(B) * (4.0 * span))[:, None]
    flat = np.where(act_f, lane_f * span + xs, 2.0 * span)
    flat += offset.repeat(K, axis=1).ravel()
    # lane code (lane if on the segment, else -1), rear, v and z of the sorted slots
    code_f = np.where(act_f, lane_f, np.int8(-1))
    rear_f = xs - length.ravel().take(sorted_at)
    vs, zs = v.ravel().take(sorted_at), z.ravel().take(sorted_at)

    # own lane: searchsorted left / right of an on-segment vehicle's own key
    idx = np.arange(N)
    pos = np.empty(N, dtype=np.int64)
    pos[sorted_at] = idx  # slot -> sorted position
    pos = pos.reshape(B, K)
    tie = flat[1:] == flat[:-1]
    tie &= act_f[1:]
    if np.count_nonzero(tie):  # equal keys (exact overlaps): the ends of their runs
        new_run = np.ones(N, dtype=bool)
        new_run[1:] = ~tie
        run_start = np.maximum.accumulate(np.where(new_run, idx, 0))
        run_last = np.ones(N, dtype=bool)
        run_last[:-1] = new_run[1:]
        run_end = np.minimum.accumulate(np.where(run_last, idx, N)[::-1])[::-1]
        own_left, own_right = run_start.take(pos), run_end.take(pos) + 1
    else:
        own_left, own_right = pos, pos + 1
    # a padding slot (x = 0, lane 0) would find the row's first position on both sides
    pad = ~state.real
    if np.count_nonzero(pad):
        own_left = np.where(pad, lo, own_left)
        own_right = np.where(pad, lo, own_right)
    gone = state.real & state.departed  # their own key is not in the array: search
    if np.count_nonzero(gone):
        g = np.flatnonzero(gone)
        q = (ln * span + x + offset).ravel()[g]
        own_left.ravel()[g] = np.searchsorted(flat, q, side="left")
        own_right.ravel()[g] = np.searchsorted(flat, q, side="right")
    # the other lane: first key >= q
    other = (1 - ln).astype(np.float64)
    other_left = np.searchsorted(flat, ((other * span + x) + offset).ravel()).reshape(B, K)
    # (lane, B, K) search positions of the leaders and followers in lane 0 and lane 1: the own
    # lane's where ln == 0, else the other lane's (integer arithmetic, cheaper than np.where)
    in1 = ln.astype(np.int64)  # lane 0 or 1
    leads = np.empty((2, B, K), dtype=np.int64)
    follows = np.empty((2, B, K), dtype=np.int64)
    for lane_pos, own in ((leads, own_right), (follows, own_left)):
        d = np.subtract(other_left, own, out=lane_pos[1])
        d *= in1  # other - own where in lane 1, else 0
        np.add(own, d, out=lane_pos[0])  # lane 0: own (in lane 0), other (in lane 1)
        np.subtract(other_left, d, out=lane_pos[1])  # lane 1: other, own
    follows -= 1

    out = np.empty((B, K, LOCAL_DIM), dtype=np.float32)
    # (bools go in as int8: the same 0 / 1, ~3x cheaper to cast)
    for j, c in enumerate((x, ln, v, z.view(np.int8), state.b_star, length)):
        out[..., j] = c
    hi = lo + K
    for which, p in enumerate((leads, follows)):
        inside = p >= lo
        inside &= p < hi
        np.clip(p, 0, N - 1, out=p)
        found = code_f.take(p) == _LANES
        found &= inside
        if which == 0:
            gap = rear_f.take(p)
            gap -= x
        else:
            gap = xs.take(p)
            np.subtract(x - length, gap, out=gap)
        gap = np.where(found, gap, L)
        dv = vs.take(p)
        dv -= v
        dv = np.where(found, dv, 0.0)
        zz = zs.take(p)
        zz &= found
        zz = zz.view(np.int8)
        for lane in (0, 1):
            col = CENTRAL_DIM + 6 * lane + 3 * which
            out[..., col] = gap[lane]
            out[..., col + 1] = dv[lane]
            out[..., col + 2] = zz[lane]
    col = CENTRAL_DIM + 12
    out[..., col] = x - length - state.emv_x[:, None]
    out[..., col + 1] = state.emv_v[:, None]
    # (a float32 mask: a bool one is cast inside the loop, ~3x slower)
    out *= state.real[..., None].astype(np.float32)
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
_LANES = np.arange(2).reshape(2, 1, 1)  # lane of each row of local()'s (lane, B, K) arrays
CENTRAL_DIM = len(CENTRAL_FEATURES)


def global_dim(K: int) -> int:
    return 7 * K
