"""Seeded randomness of the simulator: everything is a pure function of (seed, keys).

Two tools, both deterministic across runs and platforms:

* :func:`rng` -- a ``numpy.random.Generator`` for one named thing (a block of the city, the
  trajectory, the sensor noise of one frame), seeded by a ``SeedSequence`` of the world seed
  and integer keys. Different keys give independent streams.
* :func:`hash_uniform` -- vectorised counter-based uniforms (splitmix64) for many cells at
  once (traffic), without one generator per cell.
"""

from __future__ import annotations

import numpy as np

__all__ = ["TAG", "hash_uniform", "rng"]

# stream tags (never renumber: that would change every simulated scene)
TAG = {
    "line": 1,
    "block": 2,
    "traffic": 3,
    "pedestrians": 4,
    "terrain": 5,
    "trajectory": 6,
    "scan": 7,
    "pairs": 8,
}

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


def _zigzag(k: int) -> int:
    """Map any int to a non-negative int (SeedSequence entropy must be >= 0)."""
    k = int(k)
    return 2 * k if k >= 0 else -2 * k - 1


def rng(seed: int, *keys: int) -> np.random.Generator:
    """A generator for the stream ``keys`` of world ``seed``."""
    return np.random.default_rng(np.random.SeedSequence([_zigzag(seed), *(_zigzag(k) for k in keys)]))


def _mix(x: np.ndarray) -> np.ndarray:
    x = (x ^ (x >> np.uint64(30))) * _M1
    x = (x ^ (x >> np.uint64(27))) * _M2
    return x ^ (x >> np.uint64(31))


def hash_uniform(seed: int, keys: list, count: int) -> np.ndarray:
    """Uniforms in [0, 1) that depend only on ``seed`` and the integer ``keys``.

    Args:
        seed: world seed.
        keys: integer scalars or arrays (broadcast together), e.g. ``[tag, axis, line, cell]``.
        count: uniforms per key tuple.

    Returns:
        float64 array of shape ``broadcast(keys).shape + (count,)``.
    """
    arrays = np.broadcast_arrays(*[np.asarray(k, dtype=np.int64) for k in keys])
    h = np.full(arrays[0].shape, _zigzag(seed), dtype=np.uint64)
    with np.errstate(over="ignore"):
        for k in arrays:
            z = np.where(k >= 0, 2 * k, -2 * k - 1).astype(np.uint64)
            h = _mix(h ^ (z + _GOLDEN))
        j = np.arange(1, count + 1, dtype=np.uint64) * _GOLDEN
        out = _mix(h[..., None] + j)
    return (out >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)
