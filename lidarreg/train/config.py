"""The typed training configuration: nested frozen dataclasses, loaded from and dumped to YAML.

A training run is fully described by one :class:`TrainConfig`::

    model:       which network (a registered model), its keyword arguments, modules to import
    data:        where the pairs come from (the simulator, or a dataset + pair protocol),
                 the augmentation and the batch size
    optim:       Adam and gradient clipping
    schedule:    number of steps and the exponential learning-rate decay
    runtime:     seed, deterministic mode, device, AMP, threads
    logging:     metrics log, TensorBoard, progress bar
    checkpoint:  the run folder, how often to checkpoint, the exported model

Every key is checked: an unknown key is an error that lists the valid keys of its
section, and a value of the wrong type is an error naming the key and the expected type
(:class:`ConfigError`, a ``ValueError``). ``lidarreg train --dump-config`` prints the
complete default config (:func:`dump_config` of :func:`default_config`).

Defaults are the paper's where it gives them (Sec. 4 "Implement Details": Adam with
beta 0.9 / 0.999, lr 1e-3 decaying exponentially every 200000 steps until 1e-5, batch 16)
and otherwise the reference code's (the decay rate 0.7 of the PWCLO-Net family, the
augmentation of ``lidarreg.data.augment``).
"""

from __future__ import annotations

import dataclasses
import io
import os
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional, Union

import yaml

__all__ = [
    "AugmentConfig",
    "CheckpointConfig",
    "ConfigError",
    "DataConfig",
    "DatasetConfig",
    "LoggingConfig",
    "ModelConfig",
    "OptimConfig",
    "RuntimeConfig",
    "ScheduleConfig",
    "SimulatorConfig",
    "StageConfig",
    "TrainConfig",
    "ValidationConfig",
    "apply_overrides",
    "default_config",
    "dump_config",
    "load_config",
]


class ConfigError(ValueError):
    """A training config that cannot be used: unknown key, wrong type or bad value (named)."""


# ------------------------------------------------------------------------------- sections
@dataclass(frozen=True)
class ModelConfig:
    """The network: a registered model and its builder's keyword arguments.

    Any network of the model registry trains (``lidarreg.list_models()``: the recipes, the
    networks of installed packages, and those of the modules in ``imports``).
    """

    name: str = "regformer_pp_kitti"
    """A name of ``lidarreg.list_models()``."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments of the model's builder (``create_model(name, **overrides)``). For the
    recipes: fields of ``recipes.RegFormerConfig`` to change (checked by its ``override``); a
    ``sensor`` may be a preset name or a mapping of ``lidarreg.Sensor`` fields."""
    init: Optional[str] = None
    """Start from the weights of this ``lidarreg.save_model`` checkpoint (fine-tuning); None: random."""
    init_partial: bool = False
    """Load only the tensors of ``init`` whose names and shapes fit the model (for example a
    network with another pose head); the others keep their initial values and are listed in
    a warning. False: every tensor must fit."""
    imports: tuple[str, ...] = ()
    """Modules to import before the model is looked up, so that the networks they register
    are known: dotted module names (found as Python finds them from the working directory)
    or paths of ``.py`` files, e.g. ``[my_package.my_nets]``."""

    def import_modules(self) -> None:
        """Import :attr:`imports` (raises :class:`ConfigError` naming a module that cannot be imported)."""
        if not self.imports:
            return
        from lidarreg.models.registry import import_models

        try:
            import_models(self.imports)
        except ImportError as exc:
            raise ConfigError(f"model.imports: {exc}") from None

    def check(self) -> Any:
        """Check the name and the keyword arguments without building the network.

        Returns:
            The model's typed configuration where its registration provides one (the recipes:
            a ``recipes.RegFormerConfig``), else None.

        Raises:
            ConfigError: an unknown model or keyword arguments its builder does not take.
        """
        from lidarreg.models.registry import check_model_kwargs, is_model, list_models

        self.import_modules()
        if not is_model(self.name):
            raise ConfigError(f"model.name: unknown model {self.name!r}; registered models: "
                              f"{', '.join(list_models()) or 'none'} (a network of your own: name the module that "
                              "registers it in model.imports)")
        try:
            return check_model_kwargs(self.name, **self.overrides)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"model.overrides: {exc}") from None

    def regformer_config(self):
        """The ``recipes.RegFormerConfig`` of a RegFormer recipe (raises :class:`ConfigError`,
        also for a network without one)."""
        config = self.check()
        if config is None or not hasattr(config, "to_dict"):
            raise ConfigError(f"model.name: {self.name} is not a RegFormer recipe (it has no RegFormerConfig)")
        return config

    def build(self) -> Any:
        """The network, with initial weights: ``lidarreg.create_model(name, **overrides)``."""
        from lidarreg.models.registry import create_model

        self.check()
        try:
            return create_model(self.name, **self.overrides)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"model: {self.name} cannot be built: {exc}") from None


@dataclass(frozen=True)
class SimulatorConfig:
    """Pairs simulated in memory by :class:`lidarreg.data.sim.SimulatedPairs` (about 0.3 s per HDL-64 scan)."""

    sensor: Optional[Union[str, dict[str, Any]]] = None
    """A preset of ``lidarreg.data.sim.LIDAR_MODELS``, a mapping of ``lidarreg.data.sim.LidarModel`` fields,
    or None: the model's sensor preset."""
    frame_gap: Union[int, tuple[int, int]] = 10
    """Frames between source and target (10 at 10 Hz, the KITTI protocol) or a (lo, hi) range."""
    seed: int = 0
    """Seed of the simulated drives (the cities, trajectories and sensor noise)."""
    length: int = 20000
    """Number of distinct pairs (an epoch)."""
    pairs_per_world: int = 8
    stride: int = 20
    dynamic: bool = True
    """Moving cars and pedestrians."""
    cache_dir: Optional[str] = None
    """Keep every simulated scan on disk here (keyed by the simulator settings, the drive and the
    frame), so that a scan simulated once serves every frame gap, later epochs and resumed runs;
    None: no cache. An HDL-64 scan takes about 1.8 MB."""


@dataclass(frozen=True)
class DatasetConfig:
    """Pairs of a :mod:`lidarreg.data.datasets` dataset chosen by a pair protocol of :mod:`lidarreg.data.pairs`."""

    kind: str = "kitti"
    """``kitti`` (KITTIOdometry), ``nuscenes``, ``argoverse2`` or ``generic`` (GenericFolder)."""
    root: str = ""
    """The dataset root (for ``kitti`` with ``sequences: null``: one sequence folder)."""
    sequences: Optional[list[Union[int, str]]] = None
    """``kitti``: the sequences to train on (e.g. [0, 1, 2, 3, 4, 5]); None: ``root`` is one sequence."""
    options: dict[str, Any] = field(default_factory=dict)
    """Further keyword arguments of the dataset class (e.g. ``version``, ``split``, ``poses``)."""
    protocol: str = "frame-gap:10"
    """``frame-gap:K``, ``min-distance:D`` (optionally ``,start=every``, ``,rule=fcgf``,
    ``,max_gap=N``) or ``consecutive``."""


@dataclass(frozen=True)
class AugmentConfig:
    """The training augmentation of :func:`lidarreg.data.augment.augment_pair` (ground truth updated)."""

    enabled: bool = True
    max_yaw_deg: float = 45.0
    """Source yaw range, +- degrees (45 on KITTI; 30 on nuScenes)."""
    max_roll_pitch_deg: float = 1.0
    max_translation: float = 0.0
    max_dropout: float = 0.1
    """A ratio r ~ U[0, max_dropout) is drawn per cloud, each point dropped with probability r."""
    dropout_target: bool = False
    swap: float = 0.5
    """Probability of swapping source and target (``T -> T^-1``), so that training sees both
    directions of every motion (a user registers scans in either order)."""


@dataclass(frozen=True)
class DataConfig:
    """Where the training pairs come from, how they are augmented and batched."""

    source: Literal["simulator", "dataset"] = "simulator"
    simulator: SimulatorConfig = field(default_factory=SimulatorConfig)
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    batch_size: int = 16
    """Pairs per optimisation step over all processes (the paper: 16); split evenly over the ranks."""
    shuffle: bool = True
    """A new seeded permutation of the pairs every epoch (False: in order)."""
    num_workers: int = 0
    """``DataLoader`` worker processes per rank (0: load in the training process)."""


@dataclass(frozen=True)
class OptimConfig:
    """Adam (Sec. 4: beta1 = 0.9, beta2 = 0.999, lr 1e-3) and gradient clipping."""

    lr: float = 1e-3
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    weight_decay: float = 0.0
    grad_clip_norm: Optional[float] = 10.0
    """Clip the global gradient norm to this (None: no clipping; the paper is silent)."""
    train_only: tuple[str, ...] = ()
    """Train only the parameters under these module names (e.g. ``[refiner]``: a stage that
    trains the refiner over a fixed backbone); the others are frozen and their modules run in
    eval mode, so the backward stops at the trained part's inputs. Empty: train everything.
    A name that matches no parameter is an error."""


@dataclass(frozen=True)
class ScheduleConfig:
    """Steps and the learning rate: ``max(min_lr, lr * decay_rate ** (step // decay_steps))``."""

    steps: int = 600_000
    """Optimisation steps of the whole run."""
    decay_steps: int = 200_000
    """The paper decays every 200000 steps."""
    decay_rate: float = 0.7
    """Factor per decay (the paper does not give it; 0.7 as the PWCLO-Net code)."""
    min_lr: float = 1e-5
    """The paper decays "until 0.00001"."""
    staircase: bool = True
    """Decay in steps of ``decay_steps`` (True) or continuously (False)."""
    warmup_steps: int = 0
    """Linear warm-up from 0 over this many steps (0: none, as the paper)."""
    stages: tuple["StageConfig", ...] = ()
    """A curriculum: from each stage's ``step`` on, its settings replace the data's (frame gap,
    augmentation strength). Steps count on the schedule's clock (``start`` + the run's steps)."""
    start: Optional[int] = None
    """Schedule step of the run's first step (learning rate and stages). None: the ``schedule_step``
    recorded in ``model.init``'s checkpoint (a run started from committed weights continues
    their schedules), or 0."""


@dataclass(frozen=True)
class StageConfig:
    """One stage of ``schedule.stages``: settings that hold from ``step`` on (None: unchanged)."""

    step: int = 0
    frame_gap: Optional[Union[int, tuple[int, int]]] = None
    """Frames between source and target, or a (lo, hi) range drawn per pair (simulator data only)."""
    max_yaw_deg: Optional[float] = None
    max_translation: Optional[float] = None


@dataclass(frozen=True)
class ValidationConfig:
    """Validation while training on held-out simulated drives (rank 0; ``every: 0`` turns it off).

    Every ``every`` steps the model registers ``pairs_per_seed`` pairs ``gap`` frames apart of each
    drive in ``seeds`` (both directions with ``both_directions``); RR, RTE, RRE per level, the
    translation diagnostic and the true-pose injection test go to ``metrics.jsonl`` and
    TensorBoard, and the best model (by RR, then the mean of RTE / 2 m + RRE / 5 deg) to ``<dir>/best.safetensors``.
    """

    every: int = 0
    seeds: tuple[int, ...] = (2000, 2001, 2002, 2003, 2004, 2005, 2006, 2007, 2008, 2009)
    """Drive seeds used for nothing else (training uses data.simulator.seed; the demo 1000)."""
    gap: int = 10
    pairs_per_seed: int = 3
    both_directions: bool = True
    inject_true_pose: bool = True
    """Also run the network with the true pose given at level 3 (what the refiner makes of it)."""
    sensor: Optional[Union[str, dict[str, Any]]] = None
    """Simulator sensor (None: data.simulator.sensor, else the model's preset)."""
    cache_dir: Optional[str] = None
    """Scan cache of the validation drives (None: data.simulator.cache_dir)."""


@dataclass(frozen=True)
class RuntimeConfig:
    """Seeds, determinism and the device."""

    seed: int = 0
    """Seeds the initial weights, the data order, the augmentation and the model's dropout."""
    deterministic: bool = False
    """``torch.use_deterministic_algorithms`` (warn-only where an op has no deterministic
    kernel), no cuDNN benchmarking. On CPU runs are reproducible bit for bit either way."""
    device: str = "auto"
    """``auto`` (cuda:LOCAL_RANK when CUDA is available, else cpu), ``cpu``, ``cuda`` or ``cuda:N``."""
    amp: Literal["off", "bf16", "fp16"] = "off"
    """Mixed precision on CUDA: bf16 autocast, or fp16 autocast with a GradScaler; always off on CPU."""
    threads: Optional[int] = None
    """``torch.set_num_threads`` per process (None: torch's default)."""
    keep_freed_memory: bool = True
    """Let ``malloc`` reuse freed memory instead of mapping fresh pages for every large tensor
    (:func:`lidarreg.runtime.keep_freed_memory`; process-wide, Linux with glibc): about a
    quarter of a CPU training step. The process keeps its peak memory until it exits."""
    find_unused_parameters: bool = False
    """Passed to DistributedDataParallel (needed only for models with unused parameters)."""


@dataclass(frozen=True)
class LoggingConfig:
    """Metrics: a JSON-lines log (always), TensorBoard scalars, a progress bar (rank 0 only)."""

    every: int = 10
    """Steps per logged record (the means over those steps)."""
    tensorboard: bool = True
    """TensorBoard scalars under ``<dir>/tensorboard`` (a warning if tensorboard is not installed)."""
    progress: bool = True


@dataclass(frozen=True)
class CheckpointConfig:
    """The run folder and its checkpoints (written atomically, rank 0 only)."""

    dir: Optional[str] = None
    """The run folder: ``config.yaml``, ``metrics.jsonl``, ``tensorboard/``, ``checkpoints/``, the export.
    None: ``runs/<model.name>`` (a :class:`TrainConfig` fills it in)."""
    every: int = 1000
    """Steps between checkpoints (one is also written when a run stops or finishes)."""
    keep: int = 3
    """Numbered checkpoints kept besides ``checkpoints/last.pt`` (0: only last.pt)."""
    export: str = "model.safetensors"
    """The final model as a plain ``lidarreg.save_model`` checkpoint (``lidarreg.load_model`` reads it),
    written whenever a run stops, relative to ``dir``."""


@dataclass(frozen=True)
class TrainConfig:
    """A complete training run (see the module docstring)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)

    def __post_init__(self) -> None:
        if self.checkpoint.dir is None:  # the run folder of the model: runs/<model name>
            object.__setattr__(self, "checkpoint", dataclasses.replace(self.checkpoint, dir=f"runs/{self.model.name}"))
        _validate(self)

    # --------------------------------------------------------------------- conversion
    def to_dict(self) -> dict[str, Any]:
        """Plain dict (lists for tuples): what :func:`dump_config` writes."""
        return _plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, data: Any) -> "TrainConfig":
        """Build from a (partial) nested dict; missing keys take their defaults.

        Raises:
            ConfigError: unknown keys (listing the valid ones), wrong types or bad values.
        """
        return _build(cls, data, "")

    def override(self, **sections: Any) -> "TrainConfig":
        """A copy with (partial, nested) sections changed, e.g. ``override(optim={"lr": 5e-4})``.

        A new ``model.name`` moves a run folder that was the old model's default
        (``runs/<model name>``) to the new one's, unless ``checkpoint.dir`` is given too.
        """
        data = _merge(self.to_dict(), sections, "")
        new_name = data.get("model", {}).get("name") if isinstance(data.get("model"), dict) else None
        dir_given = isinstance(sections.get("checkpoint"), dict) and "dir" in sections["checkpoint"]
        if new_name != self.model.name and not dir_given and self.checkpoint.dir == f"runs/{self.model.name}":
            data["checkpoint"] = {**data["checkpoint"], "dir": None}
        return TrainConfig.from_dict(data)


# -------------------------------------------------------------------------- functions
def default_config(model: str = "regformer_pp_kitti", imports: tuple[str, ...] = ()) -> TrainConfig:
    """The default config for one registered model: its name, run folder and (for nuScenes) the
    +-30 degree yaw; ``imports``: modules that register it (``model.imports``)."""
    from lidarreg.models.registry import is_model, list_models

    ModelConfig(name=model, imports=tuple(imports)).import_modules()
    if not is_model(model):
        raise ConfigError(f"unknown model {model!r}; registered models: {', '.join(list_models())}")
    yaw = 30.0 if "nuscenes" in model else 45.0
    return TrainConfig(model=ModelConfig(name=model, imports=tuple(imports)),
                       data=DataConfig(augment=AugmentConfig(max_yaw_deg=yaw)))


def load_config(path: str | os.PathLike) -> TrainConfig:
    """Read a YAML training config (partial configs are completed with the defaults).

    Raises:
        FileNotFoundError: no such file.
        ConfigError: not YAML, not a mapping, unknown keys, wrong types, bad values.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file not found: {path}")
    try:
        data = yaml.load(path.read_text(), Loader=_Loader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path} is not valid YAML: {' '.join(str(exc).split())}") from None
    return TrainConfig.from_dict({} if data is None else data)


def dump_config(config: TrainConfig, path: str | os.PathLike | None = None, *, comments: bool = True) -> str:
    """The config as YAML (every key, sections in order); written to ``path`` if given.

    With ``comments``, the keyword arguments that ``model.overrides`` may set are listed
    (commented out) with their current values: the fields of a recipe's
    ``recipes.RegFormerConfig``, or the parameters of another network's builder.
    """
    text = yaml.dump(config.to_dict(), Dumper=_Dumper, sort_keys=False, default_flow_style=False, width=100)
    if comments:
        text = _HEADER + _with_model_fields(text, config)
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return text


def apply_overrides(config: TrainConfig, assignments: list[str]) -> TrainConfig:
    """Apply ``section.key=value`` strings (values parsed as YAML), e.g. ``optim.lr=5e-4``.

    ``model.overrides.ot_iters=20`` sets one model override.
    """
    data = config.to_dict()
    for text in assignments:
        key, sep, raw = text.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"--set expects KEY=VALUE (e.g. optim.lr=5e-4), got {text!r}")
        try:
            value = yaml.load(raw, Loader=_Loader) if raw.strip() else None  # noqa: S506
        except yaml.YAMLError:
            value = raw
        parts = key.split(".")
        node: Any = data
        for i, part in enumerate(parts[:-1]):
            if not isinstance(node, dict) or part not in node or not isinstance(node[part], dict):
                where = ".".join(parts[:i]) or "the config"
                valid = ", ".join(k for k, v in node.items() if isinstance(v, dict)) if isinstance(node, dict) else ""
                raise ConfigError(f"--set {key}: {where} has no section {part!r}; sections: {valid}")
            node = node[part]
        node[parts[-1]] = value  # unknown leaf keys are reported by from_dict
    keys = {text.partition("=")[0].strip() for text in assignments}
    if (isinstance(data.get("model"), dict) and data["model"].get("name") != config.model.name
            and "checkpoint.dir" not in keys and config.checkpoint.dir == f"runs/{config.model.name}"):
        data["checkpoint"]["dir"] = None  # the new model's run folder
    return TrainConfig.from_dict(data)


class _Dumper(yaml.SafeDumper):
    """Block-style mappings, flow-style (inline) lists."""


_Dumper.add_representer(list, lambda d, v: d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=True))


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads ``1e-3`` (YAML 1.2 floats without a dot) as a float."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+][0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."),
)


# ---------------------------------------------------------------------------- checks
def _validate(c: TrainConfig) -> None:
    def need(ok: bool, key: str, msg: str) -> None:
        if not ok:
            raise ConfigError(f"{key}: {msg}")

    d, s, o = c.data, c.schedule, c.optim
    need(d.batch_size >= 1, "data.batch_size", f"must be >= 1, got {d.batch_size}")
    need(d.num_workers >= 0, "data.num_workers", f"must be >= 0, got {d.num_workers}")
    sim = d.simulator
    gaps = (sim.frame_gap, sim.frame_gap) if isinstance(sim.frame_gap, int) else sim.frame_gap
    need(1 <= gaps[0] <= gaps[1], "data.simulator.frame_gap", f"must be >= 1 or a (lo, hi) range, got {sim.frame_gap}")
    need(sim.length >= 1, "data.simulator.length", f"must be >= 1, got {sim.length}")
    need(sim.pairs_per_world >= 1, "data.simulator.pairs_per_world", f"must be >= 1, got {sim.pairs_per_world}")
    need(sim.stride >= 1, "data.simulator.stride", f"must be >= 1, got {sim.stride}")
    kinds = ("kitti", "nuscenes", "argoverse2", "generic")
    need(d.dataset.kind in kinds, "data.dataset.kind", f"must be one of {', '.join(kinds)}, got {d.dataset.kind!r}")
    if d.source == "dataset":
        need(bool(d.dataset.root), "data.dataset.root", "must name the dataset folder (data.source is 'dataset')")
    from .data import parse_protocol  # local: data imports this module

    try:
        parse_protocol(d.dataset.protocol)
    except ValueError as exc:
        raise ConfigError(f"data.dataset.protocol: {exc}") from None
    a = d.augment
    need(a.max_yaw_deg >= 0 and a.max_roll_pitch_deg >= 0, "data.augment", "rotation ranges must be >= 0")
    need(a.max_translation >= 0, "data.augment.max_translation", f"must be >= 0, got {a.max_translation}")
    need(0 <= a.max_dropout < 1, "data.augment.max_dropout", f"must be in [0, 1), got {a.max_dropout}")
    need(o.lr > 0, "optim.lr", f"must be > 0, got {o.lr}")
    need(all(0 <= b < 1 for b in o.betas), "optim.betas", f"must be in [0, 1), got {list(o.betas)}")
    need(o.eps > 0, "optim.eps", f"must be > 0, got {o.eps}")
    need(o.weight_decay >= 0, "optim.weight_decay", f"must be >= 0, got {o.weight_decay}")
    need(o.grad_clip_norm is None or o.grad_clip_norm > 0, "optim.grad_clip_norm",
         f"must be > 0 or null, got {o.grad_clip_norm}")
    need(s.steps >= 1, "schedule.steps", f"must be >= 1, got {s.steps}")
    need(s.decay_steps >= 1, "schedule.decay_steps", f"must be >= 1, got {s.decay_steps}")
    need(0 < s.decay_rate <= 1, "schedule.decay_rate", f"must be in (0, 1], got {s.decay_rate}")
    need(0 <= s.min_lr <= o.lr, "schedule.min_lr", f"must be in [0, optim.lr = {o.lr}], got {s.min_lr}")
    need(s.warmup_steps >= 0, "schedule.warmup_steps", f"must be >= 0, got {s.warmup_steps}")
    need(s.start is None or s.start >= 0, "schedule.start", f"must be >= 0 or null, got {s.start}")
    for k, st in enumerate(s.stages):
        where = f"schedule.stages[{k}]"
        need(st.step >= 0, f"{where}.step", f"must be >= 0, got {st.step}")
        need(k == 0 or st.step > s.stages[k - 1].step, f"{where}.step", "stages must be in increasing step order")
        if st.frame_gap is not None:
            g = (st.frame_gap, st.frame_gap) if isinstance(st.frame_gap, int) else st.frame_gap
            need(1 <= g[0] <= g[1], f"{where}.frame_gap", f"must be >= 1 or a (lo, hi) range, got {st.frame_gap}")
            need(d.source == "simulator", f"{where}.frame_gap", "a frame-gap stage needs data.source: simulator")
        need(st.max_yaw_deg is None or st.max_yaw_deg >= 0, f"{where}.max_yaw_deg", "must be >= 0")
        need(st.max_translation is None or st.max_translation >= 0, f"{where}.max_translation", "must be >= 0")
    need(0 <= a.swap <= 1, "data.augment.swap", f"must be a probability in [0, 1], got {a.swap}")
    v = c.validation
    need(v.every >= 0, "validation.every", f"must be >= 0, got {v.every}")
    need(v.gap >= 1 and v.pairs_per_seed >= 1, "validation", "gap and pairs_per_seed must be >= 1")
    need(not v.every or bool(v.seeds), "validation.seeds", "must name at least one drive")
    need(not v.every or v.seeds is None or d.simulator.seed not in v.seeds or d.source != "simulator",
         "validation.seeds", f"must not contain the training seed data.simulator.seed = {d.simulator.seed}")
    r = c.runtime
    dev = r.device
    need(dev in ("auto", "cpu", "cuda") or (dev.startswith("cuda:") and dev[5:].isdigit()), "runtime.device",
         f"must be auto, cpu, cuda or cuda:N, got {dev!r}")
    need(r.threads is None or r.threads >= 1, "runtime.threads", f"must be >= 1 or null, got {r.threads}")
    need(c.logging.every >= 1, "logging.every", f"must be >= 1, got {c.logging.every}")
    k = c.checkpoint
    need(bool(k.dir), "checkpoint.dir", "must name the run folder")
    need(k.every >= 1, "checkpoint.every", f"must be >= 1, got {k.every}")
    need(k.keep >= 0, "checkpoint.keep", f"must be >= 0, got {k.keep}")
    need(bool(k.export), "checkpoint.export", "must name the exported model file")
    c.model.check()  # the model name and its keyword arguments (the recipes: RegFormerConfig.override)


# --------------------------------------------------------------------- typed building
def _describe(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if origin in (Union, types.UnionType):
        args = typing.get_args(hint)
        return " or ".join("null" if a is type(None) else _describe(a) for a in args)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(hint))
    if origin is tuple:
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_describe(args[0])}"
        return f"a list of {len(args)} ({', '.join(_describe(a) for a in args)})"
    if origin is list:
        return f"a list of {_describe(typing.get_args(hint)[0])}"
    if origin is dict or hint is dict:
        return "a mapping"
    if hint is Any:
        return "anything"
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string"}.get(hint, str(hint))


_BAD = object()


def _convert(value: Any, hint: Any) -> Any:
    """``value`` as ``hint`` asks (lists become tuples, ints floats), or ``_BAD``."""
    if hint is Any:
        return value
    origin = typing.get_origin(hint)
    if origin in (Union, types.UnionType):
        for arg in typing.get_args(hint):
            out = _convert(value, arg)
            if out is not _BAD:
                return out
        return _BAD
    if hint is type(None):
        return None if value is None else _BAD
    if origin is Literal:
        return value if value in typing.get_args(hint) else _BAD
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            return _BAD
        args = typing.get_args(hint)
        inner = [args[0]] * len(value) if len(args) == 2 and args[1] is Ellipsis else list(args)
        if len(inner) != len(value):
            return _BAD
        out = tuple(_convert(v, a) for v, a in zip(value, inner))
        return _BAD if any(v is _BAD for v in out) else out
    if origin is list:
        if not isinstance(value, (list, tuple)):
            return _BAD
        out_l = [_convert(v, typing.get_args(hint)[0]) for v in value]
        return _BAD if any(v is _BAD for v in out_l) else out_l
    if origin is dict or hint is dict:
        return dict(value) if isinstance(value, dict) and all(isinstance(k, str) for k in value) else _BAD
    if hint is bool:
        return value if isinstance(value, bool) else _BAD
    if hint is int:
        return value if isinstance(value, int) and not isinstance(value, bool) else _BAD
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # YAML 1.1 reads 1e-3 (no dot) as a string
            try:
                return float(value)
            except ValueError:
                return _BAD
        return _BAD
    if hint is str:
        return value if isinstance(value, str) else _BAD
    return value if isinstance(value, hint) else _BAD


def _build(cls: type, data: Any, prefix: str) -> Any:
    where = prefix.rstrip(".") or "the config"
    if isinstance(data, cls):
        return data
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a mapping of keys {', '.join(f.name for f in dataclasses.fields(cls))}; "
                          f"got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in data if k not in fields]
    if unknown:
        names = ", ".join(f"{prefix}{k}" for k in unknown)
        raise ConfigError(f"unknown key{'s' if len(unknown) > 1 else ''} {names} in {where}; "
                          f"valid keys: {', '.join(fields)}")
    hints = typing.get_type_hints(cls)
    values = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            values[name] = _build(hint, {} if value is None else value, f"{prefix}{name}.")
            continue
        item = _dataclass_items(hint)
        if item is not None:
            if not isinstance(value, (list, tuple)):
                raise ConfigError(f"{prefix}{name} must be a list of mappings, got {value!r}")
            values[name] = tuple(_build(item, v, f"{prefix}{name}[{k}].") for k, v in enumerate(value))
            continue
        out = _convert(value, hint)
        if out is _BAD:
            raise ConfigError(f"{prefix}{name} must be {_describe(hint)}, got {value!r}")
        values[name] = out
    try:
        return cls(**values)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _dataclass_items(hint: Any) -> type | None:
    """The dataclass ``D`` of a ``tuple[D, ...]`` hint, else None."""
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis and dataclasses.is_dataclass(args[0]):
            return args[0]
    return None


def _plain(x: Any) -> Any:
    """Dicts, lists, and Python scalars only (tuples and numpy scalars converted): YAML- and JSON-ready."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if hasattr(x, "item") and type(x).__module__ == "numpy":
        return x.item()
    return x


def _merge(base: dict, changes: dict, prefix: str) -> dict:
    out = dict(base)
    for k, v in changes.items():
        if dataclasses.is_dataclass(v):
            v = _plain(dataclasses.asdict(v))
        if isinstance(v, dict) and isinstance(out.get(k), dict) and k != "overrides" and k != "options":
            out[k] = _merge(out[k], v, f"{prefix}{k}.")
        else:
            out[k] = v
    return out


_HEADER = """\
# lidarreg training config (lidarreg train CONFIG.yaml; docs/training.md).
# Every key is shown with its default; a file may give only the keys it changes.
"""


def _model_fields(config: TrainConfig) -> tuple[str, dict[str, Any]] | None:
    """``(what, {keyword: value})`` that ``model.overrides`` may set, or None."""
    try:
        typed = config.model.check()
    except ConfigError:
        return None
    if typed is not None and hasattr(typed, "to_dict"):
        fields = {k: v for k, v in typed.to_dict().items() if k != "description"}
        return f"any field of {type(typed).__module__.split('.')[0]}.{type(typed).__name__}", fields
    import inspect

    from lidarreg.models.registry import model_entry

    try:
        sig = inspect.signature(model_entry(config.model.name).builder)
    except (TypeError, ValueError):
        return None
    fields = {}
    for p in sig.parameters.values():
        if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD):
            value = config.model.overrides.get(p.name, None if p.default is p.empty else p.default)
            fields[p.name] = _plain(value) if isinstance(value, (int, float, str, bool, list, tuple, dict, type(None))) \
                else repr(value)
    return "the keyword arguments of its builder", fields


def _with_model_fields(text: str, config: TrainConfig) -> str:
    """Insert, above ``overrides:``, the keyword arguments of the model as comments."""
    found = _model_fields(config)
    if found is None:
        return text
    what, fields = found
    buf = io.StringIO()
    for line in text.splitlines(keepends=True):
        if line.startswith("  overrides:"):
            buf.write(f"  # overrides may set {what}; {config.model.name} has:\n")
            for k, v in fields.items():
                shown = yaml.safe_dump({k: v}, default_flow_style=True, sort_keys=False, width=1000).strip()[1:-1]
                buf.write(f"  #   {shown}\n")
        buf.write(line)
    return buf.getvalue()
