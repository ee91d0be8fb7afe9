"""Training data: pair sources, the on-disk pair cache, seeded augmentation, the step sampler.

Every training pair is ``(source (N, C) float32, target (M, C) float32, T (4, 4) float32)``
with ``T`` mapping source points into the target frame (``docs/conventions.md``). Sources:

* :func:`simulated_pairs`: :class:`lidarreg.data.sim.SimulatedPairs` (optionally with its scan
  cache on disk, since an HDL-64 scan costs about 0.3 s to simulate);
* :class:`DatasetPairs`: scans of :mod:`lidarreg.data.datasets` datasets paired by a protocol of
  :mod:`lidarreg.data.pairs` (:func:`parse_protocol` reads ``frame-gap:10``, ``min-distance:10``).

Randomness is a pure function of ``(seed, step, slot)``: :class:`StepSampler` gives the
``B`` pairs of every global step (a seeded permutation per epoch, split evenly over the
ranks) as :class:`PairKey` (pair index, augmentation seed, step), and :class:`AugmentedPairs`
draws with that seed the frame gap of the curriculum stage of the step, whether the pair is
swapped, and the augmentation of :func:`lidarreg.data.augment.augment_pair`. So the data of step ``s`` does not
depend on how the run was cut into chunks, nor on the number of processes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator, NamedTuple, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from .config import AugmentConfig, DataConfig, DatasetConfig, SimulatorConfig, StageConfig

__all__ = [
    "AugmentedPairs",
    "DatasetPairs",
    "PairKey",
    "StepSampler",
    "build_pairs",
    "collate",
    "open_datasets",
    "parse_protocol",
    "simulator_sensor",
    "simulated_pairs",
    "stage_at",
    "step_seed",
]

#: tags that separate the seed streams of :func:`step_seed`
STREAM_ORDER, STREAM_AUGMENT, STREAM_MODEL = 0x0D, 0xA6, 0x3D


def step_seed(seed: int, stream: int, *keys: int) -> np.random.SeedSequence:
    """The seed of one random stream (data order, augmentation, model dropout) at some keys."""
    return np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(seed) >> 32, int(stream), *map(int, keys)])


# ------------------------------------------------------------------------- protocols
def parse_protocol(text: str):
    """A pair protocol of :mod:`lidarreg.data.pairs` from a string.

    ``frame-gap:K`` (:class:`~lidarreg.data.pairs.FrameGap`), ``min-distance:D`` with optional
    ``,start=every``, ``,rule=fcgf``, ``,max_gap=N`` (:class:`~lidarreg.data.pairs.MinDistance`),
    ``consecutive`` (:class:`~lidarreg.data.pairs.Consecutive`). Underscores may replace dashes.

    Raises:
        ValueError: an unknown protocol or bad parameters (the message shows the syntax).
    """
    from lidarreg.data.pairs import Consecutive, FrameGap, MinDistance

    syntax = "frame-gap:K, min-distance:D[,start=every][,rule=fcgf][,max_gap=N] or consecutive"
    if not isinstance(text, str):
        raise ValueError(f"expected a protocol string ({syntax}), got {text!r}")
    head, _, rest = text.strip().partition(":")
    name = head.strip().lower().replace("_", "-")
    args = [a.strip() for a in rest.split(",")] if rest.strip() else []
    try:
        if name == "consecutive" and not args:
            return Consecutive()
        if name == "frame-gap" and len(args) == 1:
            return FrameGap(int(args[0]))
        if name == "min-distance" and args:
            kwargs: dict[str, Any] = {}
            for a in args[1:]:
                k, eq, v = a.partition("=")
                if not eq or k.strip() not in ("start", "rule", "max_gap"):
                    raise ValueError(f"unknown min-distance option {a!r}")
                k = k.strip()
                kwargs[k] = (None if v.strip().lower() in ("none", "null") else int(v)) if k == "max_gap" else v.strip()
            return MinDistance(float(args[0]), **kwargs)
    except ValueError as exc:
        raise ValueError(f"bad protocol {text!r} ({exc}); expected {syntax}") from None
    raise ValueError(f"unknown protocol {text!r}; expected {syntax}")


# -------------------------------------------------------------------------- datasets
def open_datasets(cfg: DatasetConfig) -> list:
    """The :mod:`lidarreg.data.datasets` datasets a :class:`DatasetConfig` names (one per KITTI sequence)."""
    from lidarreg.data import datasets as D

    opts = dict(cfg.options)
    try:
        if cfg.kind == "kitti":
            seqs = cfg.sequences if cfg.sequences is not None else [None]
            return [D.KITTIOdometry(cfg.root, s, **opts) for s in seqs]
        if cfg.sequences is not None:
            raise ValueError(f"data.dataset.sequences is only for kind 'kitti' (kind is {cfg.kind!r})")
        cls = {"nuscenes": D.NuScenes, "argoverse2": D.Argoverse2, "generic": D.GenericFolder}[cfg.kind]
        return [cls(cfg.root, **opts)]
    except TypeError as exc:  # bad keyword options
        raise ValueError(f"data.dataset.options: {exc}") from None


class DatasetPairs(Dataset):
    """Pairs of scans of sequence datasets, chosen by a pair protocol.

    Item ``i`` is ``(source, target, T)`` (float32 tensors; all columns of the scans are
    kept, x, y, z first); :attr:`pairs` holds ``(dataset number, lidarreg.data.pairs.Pair)``.

    Args:
        datasets: :mod:`lidarreg.data.datasets` datasets (their poses define the ground truth).
        protocol: a :class:`lidarreg.data.pairs.PairProtocol` or a string for :func:`parse_protocol`.
    """

    def __init__(self, datasets: Sequence, protocol) -> None:
        self.datasets = list(datasets)
        self.protocol = parse_protocol(protocol) if isinstance(protocol, str) else protocol
        self.pairs = [(d, p) for d, ds in enumerate(self.datasets) for p in self.protocol.pairs(ds)]
        if not self.pairs:
            raise ValueError(f"the protocol {self.protocol!r} gives no pairs on {len(self.datasets)} dataset(s)")

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, i: int):
        d, pair = self.pairs[int(i)]
        ds = self.datasets[d]
        src = torch.from_numpy(np.ascontiguousarray(ds[pair.source_index].points, dtype=np.float32))
        tgt = torch.from_numpy(np.ascontiguousarray(ds[pair.target_index].points, dtype=np.float32))
        return src, tgt, torch.from_numpy(pair.T_source_to_target.astype(np.float32))


# ------------------------------------------------------------------------- simulator
def simulator_sensor(sensor, model_sensor):
    """The simulator's sensor: ``sensor`` (a preset of ``lidarreg.data.sim.LIDAR_MODELS`` or a mapping of
    :class:`lidarreg.data.sim.LidarModel` fields) or, when it is None, the model's sensor preset
    ``model_sensor`` (a preset name, or a :class:`lidarreg.Sensor` equal to a preset).

    Raises:
        ValueError: an unknown preset or field, or no sensor to simulate.
    """
    from lidarreg.data.sim import LIDAR_MODELS, LidarModel

    if sensor is None:
        if model_sensor is not None and not isinstance(model_sensor, str):
            from lidarreg.sensors import SENSOR_PRESETS

            name = getattr(model_sensor, "name", None)
            if isinstance(name, str) and SENSOR_PRESETS.get(name.lower()) == model_sensor:
                model_sensor = name
        if not isinstance(model_sensor, str) or model_sensor.lower() not in LIDAR_MODELS:
            raise ValueError("data.simulator.sensor must be given when the model's sensor is not a simulator preset "
                             f"({', '.join(sorted(LIDAR_MODELS))})")
        return model_sensor.lower()
    if isinstance(sensor, str):
        if sensor.lower() not in LIDAR_MODELS:
            raise ValueError(f"data.simulator.sensor: unknown preset {sensor!r}; "
                             f"presets: {', '.join(sorted(LIDAR_MODELS))}")
        return sensor.lower()
    spec = dict(sensor)
    names = [f.name for f in dataclasses.fields(LidarModel)]
    unknown = sorted(set(spec) - set(names))
    if unknown:
        raise ValueError(f"data.simulator.sensor: unknown LidarModel field(s) {', '.join(unknown)}; "
                         f"valid: {', '.join(names)}")
    for k in ("elevations", "azimuth_offsets"):
        if k in spec:
            spec[k] = tuple(float(v) for v in spec[k])
    if "ego_boxes" in spec:
        spec["ego_boxes"] = tuple(tuple(float(v) for v in b) for b in spec["ego_boxes"])
    spec.setdefault("name", "custom")
    try:
        return LidarModel(**spec)
    except TypeError as exc:
        raise ValueError(f"data.simulator.sensor: {exc}") from None


def simulated_pairs(cfg: SimulatorConfig, model_sensor=None) -> Dataset:
    """:class:`lidarreg.data.sim.SimulatedPairs` of a :class:`SimulatorConfig` (with its scan cache in
    ``cache_dir`` when set). ``model_sensor``: the model's sensor, used when ``cfg.sensor`` is None."""
    from lidarreg.data.sim import SimulatedPairs

    sensor = simulator_sensor(cfg.sensor, model_sensor)
    gap = cfg.frame_gap if isinstance(cfg.frame_gap, int) else tuple(cfg.frame_gap)
    return SimulatedPairs(sensor, gap, seed=cfg.seed, length=cfg.length, pairs_per_world=cfg.pairs_per_world,
                          stride=cfg.stride, dynamic=cfg.dynamic, cache_dir=cfg.cache_dir)


def build_pairs(cfg: DataConfig, model_sensor=None) -> Dataset:
    """The (unaugmented) pair dataset of a :class:`DataConfig`."""
    if cfg.source == "simulator":
        return simulated_pairs(cfg.simulator, model_sensor)
    return DatasetPairs(open_datasets(cfg.dataset), cfg.dataset.protocol)


# ---------------------------------------------------------------------- augmentation
class PairKey(NamedTuple):
    """One element of a step's batch: the pair, the seed of its random draws, the global step."""

    index: int
    seed: np.random.SeedSequence
    step: int = 0


def stage_at(stages: Sequence[StageConfig], step: int) -> dict[str, Any]:
    """The settings in force at schedule step ``step``: every stage with ``stage.step <= step``
    applied in order (their non-None fields), as a dict (empty before the first stage)."""
    out: dict[str, Any] = {}
    for st in stages:
        if st.step > step:
            break
        out.update({k: v for k, v in dataclasses.asdict(st).items() if k != "step" and v is not None})
    return out


class AugmentedPairs(Dataset):
    """``pairs`` with seeded randomness: item ``PairKey(index, seed, step)`` is pair ``index``,

    1. at the frame gap of the curriculum stage in force at ``start + step`` (drawn from its
       range; pair datasets with a ``pair(i, gap, reverse=)`` method, i.e. the simulator),
    2. swapped with probability ``cfg.swap`` (source and target exchanged, ``T -> T^-1``),
    3. augmented by :func:`lidarreg.data.augment.augment_pair` (the stage's yaw / translation
       ranges replace the config's),

    all drawn from ``numpy.random.default_rng(seed)`` in this order. A plain ``(index, seed)``
    key counts as step 0. With ``cfg.enabled`` False only steps 1-2 happen.
    """

    def __init__(self, pairs: Dataset, cfg: AugmentConfig, stages: Sequence[StageConfig] = (), start: int = 0) -> None:
        self.pairs = pairs
        self.cfg = cfg
        self.stages = tuple(stages)
        self.start = int(start)

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, key):
        index, seed, step = (tuple(key) + (0,))[:3]
        stage = stage_at(self.stages, self.start + int(step))
        rng = np.random.default_rng(seed)
        gap = None
        if "frame_gap" in stage:
            g = stage["frame_gap"]
            lo, hi = (g, g) if isinstance(g, int) else g
            gap = int(rng.integers(lo, hi + 1))
        reverse = bool(rng.random() < self.cfg.swap)
        if hasattr(self.pairs, "pair"):
            src, tgt, T = self.pairs.pair(int(index), gap, reverse=reverse)[:3]
        else:
            src, tgt, T = self.pairs[int(index)][:3]
            if reverse:
                from lidarreg.geometry import se3_inverse

                src, tgt, T = tgt, src, se3_inverse(T.double()).to(T.dtype)
        c = self.cfg
        if c.enabled:
            from lidarreg.data.augment import augment_pair

            src, tgt, T = augment_pair(src, tgt, T, rng, max_yaw_deg=stage.get("max_yaw_deg", c.max_yaw_deg),
                                       max_roll_pitch_deg=c.max_roll_pitch_deg,
                                       max_translation=stage.get("max_translation", c.max_translation),
                                       max_dropout=c.max_dropout, dropout_target=c.dropout_target)
        return src, tgt, T


def collate(batch):
    """``[(source, target, T), ...]`` -> (list of sources, list of targets, (B, 4, 4) T)."""
    return [b[0] for b in batch], [b[1] for b in batch], torch.stack([b[2] for b in batch])


# --------------------------------------------------------------------------- sampler
class StepSampler(torch.utils.data.Sampler):
    """The batches of global steps ``start .. stop - 1`` for one rank (a ``batch_sampler``).

    The pairs of epoch ``e`` are taken in a seeded permutation (or in order), ``batch``
    at a time (an incomplete last batch is dropped); step ``s`` is batch ``s % n`` of
    epoch ``s // n``. Rank ``r`` of ``W`` takes the ``r``-th of ``W`` contiguous equal
    parts of the global batch. Every element is ``(pair index, augmentation seed)``,
    the seed depending on ``(seed, step, slot in the global batch)`` only: a :class:`PairKey`.

    Args:
        length: pairs in the dataset.
        batch: global batch size (divisible by ``world_size``).
        seed: run seed.
        start, stop: the global steps to yield.
        rank, world_size: this process of the distributed group.
        shuffle: a new permutation every epoch (False: in order).
    """

    def __init__(self, length: int, batch: int, seed: int, start: int, stop: int, *, rank: int = 0,
                 world_size: int = 1, shuffle: bool = True) -> None:
        if batch % world_size:
            raise ValueError(f"data.batch_size ({batch}) must be divisible by the number of processes ({world_size})")
        if length < batch:
            raise ValueError(f"the data has {length} pairs, fewer than data.batch_size ({batch})")
        self.length, self.batch, self.seed = int(length), int(batch), int(seed)
        self.start, self.stop = int(start), int(stop)
        self.rank, self.world_size, self.shuffle = int(rank), int(world_size), bool(shuffle)
        self.steps_per_epoch = self.length // self.batch
        self._perm: tuple[int, np.ndarray] | None = None

    def position(self, step: int) -> dict[str, int]:
        """Where global step ``step`` is: epoch and batch in the epoch."""
        return {"step": int(step), "epoch": int(step) // self.steps_per_epoch,
                "batch": int(step) % self.steps_per_epoch, "steps_per_epoch": self.steps_per_epoch}

    def _permutation(self, epoch: int) -> np.ndarray:
        if self._perm is None or self._perm[0] != epoch:
            if self.shuffle:
                perm = np.random.default_rng(step_seed(self.seed, STREAM_ORDER, epoch)).permutation(self.length)
            else:
                perm = np.arange(self.length)
            self._perm = (epoch, perm)
        return self._perm[1]

    def global_batch(self, step: int) -> list[PairKey]:
        """All ``B`` elements of global step ``step`` (every rank's part, in rank order)."""
        epoch, b = divmod(int(step), self.steps_per_epoch)
        idx = self._permutation(epoch)[b * self.batch:(b + 1) * self.batch]
        return [PairKey(int(i), step_seed(self.seed, STREAM_AUGMENT, step, j), int(step)) for j, i in enumerate(idx)]

    def batch_of(self, step: int) -> list[PairKey]:
        """This rank's part of global step ``step``."""
        per = self.batch // self.world_size
        return self.global_batch(step)[self.rank * per:(self.rank + 1) * per]

    def __iter__(self) -> Iterator[list[PairKey]]:
        for step in range(self.start, self.stop):
            yield self.batch_of(step)

    def __len__(self) -> int:
        return max(0, self.stop - self.start)
