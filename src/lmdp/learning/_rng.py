"""A small explicit random generator for compiled loops: xoshiro256** seeded by splitmix64.

numba's ``np.random`` inside jitted code has hidden global state; these functions keep the
state in an array the caller owns, so the same seed gives the same run, in any order of calls.
"""

from __future__ import annotations

import numpy as np
from numba import njit, uint64

_MASK = (1 << 64) - 1


def new_state(seed) -> np.ndarray:
    """Generator state (4 x uint64) from ``seed``: an int, a numpy Generator or None."""
    try:
        rng = np.random.default_rng(seed)
    except (TypeError, ValueError) as exc:
        raise type(exc)(f"seed must be a non-negative integer, a numpy Generator or None, got {seed!r} ({exc})") from None
    x = int(rng.integers(0, 2**63, dtype=np.int64))
    out = np.empty(4, dtype=np.uint64)
    for i in range(4):  # splitmix64
        x = (x + 0x9E3779B97F4A7C15) & _MASK
        z = x
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK
        out[i] = z ^ (z >> 31)
    if not out.any():
        out[0] = 1
    return out


@njit(inline="always")
def _rotl(x, k):
    return (x << uint64(k)) | (x >> uint64(64 - k))


@njit(cache=True)
def next_u64(s):
    """Next 64-bit output of xoshiro256** (advances ``s`` in place)."""
    result = _rotl(s[1] * uint64(5), 7) * uint64(9)
    t = s[1] << uint64(17)
    s[2] ^= s[0]
    s[3] ^= s[1]
    s[1] ^= s[2]
    s[0] ^= s[3]
    s[2] ^= t
    s[3] = _rotl(s[3], 45)
    return result


@njit(cache=True)
def uniform(s):
    """A double in [0, 1) from the top 53 bits."""
    return float(next_u64(s) >> uint64(11)) * (1.0 / 9007199254740992.0)
