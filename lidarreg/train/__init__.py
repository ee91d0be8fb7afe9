"""``lidarreg.train``: training any registered network, the recipes and your own (``lidarreg train CONFIG.yaml``).

* :mod:`~lidarreg.train.config`: the typed YAML config (:class:`TrainConfig`,
  :func:`load_config`, :func:`dump_config`, :func:`default_config`);
* :mod:`~lidarreg.train.data`: pair sources (the simulator with its scan cache, datasets +
  protocols), the seeded step sampler, the curriculum stages, swapping and augmentation;
* :mod:`~lidarreg.train.validation`: validation on held-out simulated drives while training;
* :mod:`~lidarreg.train.trainer`: :class:`Trainer` (Adam + exponential decay, clipping,
  AMP, DDP, atomic checkpoints, exact resume, TensorBoard / JSON-lines / tqdm logging).

>>> from lidarreg.train import Trainer, default_config
>>> config = default_config("regformer_pp_kitti").override(schedule={"steps": 100})
>>> Trainer(config).fit(max_minutes=10)  # doctest: +SKIP

See ``docs/training.md``.
"""

from .config import (
    AugmentConfig,
    CheckpointConfig,
    ConfigError,
    DataConfig,
    DatasetConfig,
    LoggingConfig,
    ModelConfig,
    OptimConfig,
    RuntimeConfig,
    ScheduleConfig,
    SimulatorConfig,
    StageConfig,
    TrainConfig,
    ValidationConfig,
    apply_overrides,
    default_config,
    dump_config,
    load_config,
)
from .data import AugmentedPairs, DatasetPairs, PairKey, StepSampler, build_pairs, parse_protocol, stage_at
from .trainer import CHECKPOINT_FORMAT, TrainResult, Trainer, learning_rate, load_checkpoint, save_checkpoint

__all__ = [
    "CHECKPOINT_FORMAT",
    "AugmentConfig",
    "AugmentedPairs",
    "CheckpointConfig",
    "ConfigError",
    "DataConfig",
    "DatasetConfig",
    "DatasetPairs",
    "LoggingConfig",
    "ModelConfig",
    "OptimConfig",
    "PairKey",
    "RuntimeConfig",
    "ScheduleConfig",
    "SimulatorConfig",
    "StageConfig",
    "StepSampler",
    "TrainConfig",
    "TrainResult",
    "Trainer",
    "ValidationConfig",
    "apply_overrides",
    "build_pairs",
    "default_config",
    "dump_config",
    "learning_rate",
    "load_checkpoint",
    "load_config",
    "parse_protocol",
    "save_checkpoint",
    "stage_at",
]
