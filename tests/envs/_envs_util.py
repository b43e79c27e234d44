"""Helpers shared by the env tests."""

from __future__ import annotations

import math

import numpy as np

#: An exact scenario whose front lane-0 vehicle (x = 149) departs within the first steps, so the
#: env tests see an agent leave mid-episode.
SCENARIO = {
    "x": [30.0, 60.0, 149.0, 45.0, 90.0],
    "lane": [0, 0, 0, 1, 1],
    "length": [4.5, 5.0, 4.0, 5.5, 4.2],
    "b_star": [3.0, 3.5, 4.0, 2.5, 3.2],
    "v_b": 5.0,
}


def same(a, b) -> bool:
    """Deep equality of env outputs that treats NaN as equal to NaN (dicts, lists, arrays)."""
    if isinstance(a, dict) or (hasattr(a, "keys") and hasattr(a, "__getitem__")):
        return set(a.keys()) == set(b.keys()) and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return (
            a.shape == b.shape
            and a.dtype == b.dtype
            and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
        )
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b
