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
from dqjl_marl.core.state import State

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
    obs = np.stack(
        (state.x, state.lane, state.v, state.z, state.b_star, state.length), axis=-1
    ).astype(np.float32)
    obs *= act[..., None]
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
    """
    x, ln, v, z, length = state.x, state.lane, state.v, state.z, state.length
    B, K = x.shape
    act = state.real & ~state.departed
    L = params.road_length
    xi, xj = x[:, :, None], x[:, None, :]
    other = act[:, None, :] & ~np.eye(K, dtype=bool)[None]
    ahead = xj >= xi
    feats = [central_rows(state)]
    for lane in (0, 1):
        cand = other & (ln[:, None, :] == lane)
        for lead in (True, False):
            sel = cand & (ahead if lead else ~ahead)
            gap_all = (xj - length[:, None, :] - xi) if lead else (xi - length[:, :, None] - xj)
            gap_all = np.where(sel, gap_all, np.inf)
            # nearest by position: for leaders the smallest x_j, for followers the largest
            dist = np.where(sel, np.abs(xj - xi), np.inf)
            j = np.argmin(dist, axis=2)
            found = np.isfinite(np.take_along_axis(dist, j[..., None], 2)[..., 0])
            gap = np.take_along_axis(gap_all, j[..., None], 2)[..., 0]
            vj = np.take_along_axis(v, j, 1)
            zj = np.take_along_axis(z, j, 1)
            feats.append(np.where(found, gap, L)[..., None])
            feats.append(np.where(found, vj - v, 0.0)[..., None])
            feats.append(np.where(found, zj, 0.0)[..., None])
    feats.append((x - length - state.emv_x[:, None])[..., None])
    feats.append(np.broadcast_to(state.emv_v[:, None], (B, K))[..., None])
    obs = np.concatenate(feats, axis=-1).astype(np.float32)
    obs *= state.real[..., None]
    return obs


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
