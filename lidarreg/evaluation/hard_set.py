"""The hard validation set: simulated pairs on which a registration can fail, for calibrating a confidence.

A confidence is only useful if it says so when a pose is wrong, so the set it is calibrated
on must hold wrong poses of every kind a user meets, not only the easy 10-frame pairs:

* ``gap-K``: the scans ``K`` frames apart (``gaps``, 10 to 80: 5 to 45 m), from two anchor
  frames of each drive, in both orders;
* ``cross``: a scan of one drive against a scan of another (no pose is right: every
  estimate is a failure);
* ``crop-half`` / ``crop-quarter``: the source of a ``gap-10`` / ``gap-20`` pair cut to half
  or a quarter of its azimuth (the sector drawn from the seed), in both orders;
* ``sparse-K``: the gaps of a drive through a city of parks with few buildings
  (:data:`SPARSE_WORLD`), little upright structure.

Seeds are used for nothing else in the project (training draws 62-bit world seeds, the
validation 2000-2009, the demo 1000, the card 1000-1004): :data:`CALIBRATION_SEEDS` choose
the confidence threshold, :data:`TEST_SEEDS` are held out to check it, and
:data:`SECOND_TEST_SEEDS` are a second held-out set, drawn after the confidence's settings were
chosen, :data:`THIRD_TEST_SEEDS` a third, drawn after the refinement's fallback and the far
search's retry were chosen, and :data:`FOURTH_TEST_SEEDS` a fourth, of eight normal drives and
three sparse ones, drawn after every setting of the bundled network was chosen (docs/evaluation.md).
Scans are cached on disk (``cache_dir``) as the training's scan cache.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

__all__ = ["CALIBRATION_SEEDS", "FOURTH_TEST_SEEDS", "GAPS", "HardPair", "SECOND_TEST_SEEDS", "SPARSE_WORLD", "TEST_SEEDS",
           "THIRD_TEST_SEEDS", "hard_pairs"]

#: (normal drives, drives of the sparse city) of the calibration: they chose the threshold
CALIBRATION_SEEDS: tuple[tuple[int, ...], tuple[int, ...]] = ((6000, 6001, 6002), (6003,))
#: (normal drives, drives of the sparse city) of the held-out test of the threshold
TEST_SEEDS: tuple[tuple[int, ...], tuple[int, ...]] = ((6100, 6101, 6102), (6103,))
#: a second held-out set, drawn after the confidence's rival factor and threshold were chosen
#: (the first held-out set's numbers were printed beside the calibration's while they were)
SECOND_TEST_SEEDS: tuple[tuple[int, ...], tuple[int, ...]] = ((6300, 6301, 6302), (6303,))
#: a third held-out set, drawn after the refinement's fallback and the far search's retry by the
#: confidence were chosen (on the calibration drives; the second set's failures had prompted them)
THIRD_TEST_SEEDS: tuple[tuple[int, ...], tuple[int, ...]] = ((6400, 6401, 6402), (6403,))
#: a fourth held-out set, larger (eight normal drives, three of the sparse city), drawn after every
#: setting of the bundled network and of the confidence was chosen
FOURTH_TEST_SEEDS: tuple[tuple[int, ...], tuple[int, ...]] = ((7000, 7001, 7002, 7003, 7004, 7005, 7006, 7007),
                                                              (7008, 7009, 7010))
#: frame gaps of the ``gap-K`` pairs
GAPS: tuple[int, ...] = (10, 20, 40, 60, 80)
#: the anchor frames of every drive's gaps
ANCHORS: tuple[int, ...] = (0, 80)
#: :class:`lidarreg.data.sim.WorldConfig` fields of the sparse city: parks, few houses, no towers
SPARSE_WORLD: dict[str, float] = {"p_urban": 0.0, "p_residential": 0.1, "traffic_density": 0.3}


@dataclass(frozen=True)
class HardPair:
    """One pair of the set: ``source`` (N, 4), ``target`` (M, 4), the true source -> target
    ``T`` (4, 4) float64 (None: no pose is right), ``kind`` (``gap-40``, ``cross``, ...) and the seed."""

    source: np.ndarray = field(repr=False)
    target: np.ndarray = field(repr=False)
    T: np.ndarray | None = field(repr=False)
    kind: str
    seed: int


_SIMULATORS: dict[tuple[str, int, bool], Any] = {}


def _scan(sensor: str, seed: int, frame: int, sparse: bool, cache_dir: Path | None) -> tuple[np.ndarray, np.ndarray]:
    from ..data.sim import Simulator, WorldConfig
    from ..data.sim.dataset import cached_scan

    path = None
    if cache_dir is not None:
        key = json.dumps({"format": "hard-1", "sensor": sensor, "seed": int(seed), "sparse": sparse}, sort_keys=True)
        path = cache_dir / ("hard_" + hashlib.sha256(key.encode()).hexdigest()[:16]) / f"f{int(frame):05d}.npz"

    def simulate():
        sim = _SIMULATORS.get((sensor, seed, sparse))
        if sim is None:
            sim = Simulator(sensor, seed=int(seed), world_config=WorldConfig(**SPARSE_WORLD) if sparse else None)
            _SIMULATORS.clear()  # one world at a time
            _SIMULATORS[(sensor, seed, sparse)] = sim
        return sim.scan(int(frame), sim.trajectory(max(ANCHORS) + max(GAPS) + 1))

    points, pose, _ = cached_scan(path, simulate)
    return points, pose


def _crop(points: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """The points within a sector of ``fraction`` of the full azimuth, starting at a random heading."""
    az = np.arctan2(points[:, 1], points[:, 0])
    start = rng.uniform(-np.pi, np.pi)
    keep = np.mod(az - start, 2 * np.pi) < fraction * 2 * np.pi
    return points[keep]


def hard_pairs(seeds: tuple[Sequence[int], Sequence[int]] = CALIBRATION_SEEDS, *, sensor: str = "hdl64",
               gaps: Sequence[int] = GAPS, cache_dir: str | os.PathLike[str] | None = None) -> list[HardPair]:
    """The pairs of the set (see the module docstring).

    Args:
        seeds: ``(normal drives, sparse drives)``; :data:`CALIBRATION_SEEDS`, :data:`TEST_SEEDS`,
            :data:`SECOND_TEST_SEEDS` or :data:`THIRD_TEST_SEEDS`.
        sensor: a simulator preset.
        gaps: the frame gaps.
        cache_dir: folder of the scan cache (None: simulate every time).

    Returns:
        ``gap-K`` pairs of every drive (both orders), ``crop-half`` / ``crop-quarter`` pairs
        of the normal drives (both orders), ``cross`` pairs between consecutive normal drives
        (both orders), ``sparse-K`` pairs of the sparse drives (both orders).
    """
    normal, sparse = (tuple(int(s) for s in x) for x in seeds)
    cache = None if cache_dir is None else Path(cache_dir)
    out: list[HardPair] = []

    def both(ps, Ps, pt, Pt, kind, seed):
        T = np.linalg.inv(Pt) @ Ps
        out.append(HardPair(ps, pt, T, kind, seed))
        out.append(HardPair(pt, ps, np.linalg.inv(T), kind, seed))

    for seed in normal + sparse:
        is_sparse = seed in sparse
        for a in ANCHORS:
            pa, Pa = _scan(sensor, seed, a, is_sparse, cache)
            for g in gaps:
                pb, Pb = _scan(sensor, seed, a + g, is_sparse, cache)
                both(pa, Pa, pb, Pb, f"{'sparse' if is_sparse else 'gap'}-{g}", seed)
                if not is_sparse and g in (10, 20):
                    rng = np.random.default_rng([seed, a, g])
                    frac, kind = (0.5, "crop-half") if g == 10 else (0.25, "crop-quarter")
                    both(_crop(pa, frac, rng), Pa, pb, Pb, kind, seed)
    for s1, s2 in zip(normal, normal[1:] + normal[:1]):
        if s1 == s2:
            continue
        for a in ANCHORS:
            p1, _ = _scan(sensor, s1, a, False, cache)
            p2, _ = _scan(sensor, s2, a + 10, False, cache)
            out.append(HardPair(p1, p2, None, "cross", s1))
            out.append(HardPair(p2, p1, None, "cross", s2))
    return out

