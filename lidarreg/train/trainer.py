"""The training loop: Adam + exponential decay, clipping, AMP, DDP, exact resume, logging.

One :class:`Trainer` runs one process of a training run (``torchrun`` starts several;
without it the group has one process). The run is a pure function of its config and
the step number:

* the pairs of step ``s`` and their augmentation come from ``(seed, s)``
  (:class:`lidarreg.train.data.StepSampler`); the model's own randomness (stochastic
  depth) is reseeded from ``(seed, s, rank)`` before every step;
* a checkpoint (``checkpoints/last.pt``, written atomically) holds the model, the Adam
  moments, the scheduler, the GradScaler, the step, the sampler position, the metrics of
  the unfinished logging window and every rank's RNG states.

So ``--resume`` continues exactly where the checkpoint was taken, and on CPU a run cut
into chunks (``--max-steps``/``--max-minutes``, or killed) ends bit for bit where an
uninterrupted run does: weights, optimizer state and logged losses.

Distributed (``torchrun --nproc_per_node=N -m lidarreg train ...``): the group is set up
from the ``torchrun`` environment (NCCL on CUDA, gloo on CPU), the model is wrapped in
``DistributedDataParallel``, every rank takes an equal contiguous part of the global batch
(``data.batch_size``), and only rank 0 logs and writes files. Since the loss is a batch
mean and DDP averages the gradients, N ranks of B / N pairs give the gradients of one
process on the whole batch of B.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import signal
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from ..models.protocol import loss_total, model_sensor
from ..runtime import keep_freed_memory
from .config import ConfigError, TrainConfig, dump_config
from .data import STREAM_MODEL, AugmentedPairs, StepSampler, build_pairs, collate, step_seed

__all__ = ["CHECKPOINT_FORMAT", "TrainResult", "Trainer", "export_training_checkpoint", "learning_rate", "load_checkpoint",
           "save_checkpoint"]

#: the ``format`` entry of a training checkpoint
CHECKPOINT_FORMAT = "lidarreg-train-1"

#: the per-step metrics, in the order they are all-reduced
METRICS = ("loss", "loss_trans", "loss_rot", "l0", "l1", "l2", "l3", "rte_m", "rre_deg", "grad_norm", "k_t", "k_r",
           "skipped")
#: metrics that only some models have (the parts of a RegistrationLossOutput, the learnable k_t / k_r):
#: left out of the log for the others
OPTIONAL_METRICS = ("loss_trans", "loss_rot", "l0", "l1", "l2", "l3", "k_t", "k_r")


def _loss_weights(model: nn.Module) -> tuple[Tensor | None, Tensor | None]:
    """The learnable ``k_t``, ``k_r`` of the model's :class:`lidarreg.RegistrationLoss` (its ``criterion``
    or the first one among its modules), or ``(None, None)``."""
    from ..layers.loss import RegistrationLoss

    crit = getattr(model, "criterion", None)
    if not isinstance(crit, RegistrationLoss):
        crit = next((m for m in model.modules() if isinstance(m, RegistrationLoss)), None)
    if crit is None:
        return None, None
    return getattr(crit, "k_t", None), getattr(crit, "k_r", None)


def _json_default(value: Any) -> Any:
    import dataclasses

    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    if hasattr(value, "item"):
        return value.item()
    return str(value)


def _completed(saved: dict[str, Any]) -> dict[str, Any]:
    """A saved config with the keys of this version filled in with their defaults (a checkpoint
    written before a key existed compares equal to the same run now)."""
    try:
        return TrainConfig.from_dict(saved).to_dict()
    except ConfigError:
        return saved


def learning_rate(step: int, config: TrainConfig) -> float:
    """Learning rate of step ``step`` (0-based): the paper's exponential decay (Sec. 4).

    ``max(min_lr, lr * decay_rate ** (step // decay_steps))`` (``step / decay_steps`` when not
    ``staircase``), times ``(step + 1) / warmup_steps`` during a warm-up.
    """
    o, s = config.optim, config.schedule
    e = step // s.decay_steps if s.staircase else step / s.decay_steps
    lr = max(s.min_lr, o.lr * s.decay_rate ** e)
    if step < s.warmup_steps:
        lr *= (step + 1) / s.warmup_steps
    return lr


# ----------------------------------------------------------------------- checkpoints
def _atomic_torch_save(obj: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        _umask_mode(tmp)
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _umask_mode(path: str) -> None:
    """Give a ``mkstemp`` file (0600) the mode of an ordinary new file (0666 minus the umask)."""
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, 0o666 & ~mask)


def save_checkpoint(state: dict[str, Any], path: str | os.PathLike) -> Path:
    """Write a training checkpoint atomically (temp file in the same folder, fsync, rename)."""
    path = Path(path)
    _atomic_torch_save({"format": CHECKPOINT_FORMAT, **state}, path)
    return path


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a training checkpoint (tensors, numbers, strings only: ``weights_only`` loading).

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a lidarreg training checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"training checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling error is a bad file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"{path} is not a readable training checkpoint: {first}") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a lidarreg training checkpoint")
    return state


def _rng_state() -> dict[str, Any]:
    """The global RNG states (torch, CUDA, numpy, Python) as checkpoint-safe values."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached": float(cached)},
        "python": {"version": version, "internal": list(internal), "gauss": gauss},
    }


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["internal"]), p["gauss"]))


# ------------------------------------------------------------------------ the module
def freeze_except(model: nn.Module, names: Sequence[str]) -> list[nn.Module]:
    """Freeze every parameter of ``model`` outside the modules ``names`` (``optim.train_only``).

    Returns the largest submodules left without a trainable parameter (they are to run in
    eval mode); nothing when ``names`` is empty. Raises :class:`ConfigError` for a name that
    matches no parameter.
    """
    if not names:
        return []
    params = dict(model.named_parameters())
    under = lambda n, prefix: n == prefix or n.startswith(prefix + ".")  # noqa: E731
    for prefix in names:
        if not any(under(n, prefix) for n in params):
            tops = sorted({n.split(".")[0] for n in params})
            raise ConfigError(f"optim.train_only: {prefix!r} names no parameters of the model; "
                              f"its modules are {', '.join(tops)}")
    for n, p in params.items():
        p.requires_grad_(any(under(n, prefix) for prefix in names))

    frozen: list[nn.Module] = []

    def visit(module: nn.Module) -> None:
        own = list(module.parameters())
        if own and not any(p.requires_grad for p in own):
            frozen.append(module)
            return
        for child in module.children():
            visit(child)

    visit(model)
    return frozen


class _LossModule(nn.Module):
    """What DDP wraps: the model and its loss, tensors out. ``frozen`` modules (of
    ``optim.train_only``) run in eval mode whenever the model trains."""

    def __init__(self, model: nn.Module, frozen: Sequence[nn.Module] = ()) -> None:
        super().__init__()
        self.model = model
        self._frozen = list(frozen)

    def forward(self, source: list[Tensor], target: list[Tensor], T: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(total loss, the loss's parts: [trans l0, rot l0, level 0..3] or empty, (B, 4, 4) output transform).

        The parts are those of a :class:`lidarreg.RegistrationLossOutput` (or any loss object with
        ``trans``, ``rot`` and ``level``); a model whose loss is a plain tensor has none.
        """
        for m in self._frozen:
            m.train(False)
        out = self.model(source, target)
        loss = self.model.loss(out, T)
        total = loss_total(loss)
        parts = total.new_zeros(0)
        trans, rot, level = (getattr(loss, k, None) for k in ("trans", "rot", "level"))
        if trans is not None and rot is not None and level is not None:
            lv = level.reshape(-1)[:4]
            lv = torch.cat([lv, lv.new_full((4 - lv.numel(),), float("nan"))]) if lv.numel() < 4 else lv
            parts = torch.cat([trans.reshape(-1)[:1], rot.reshape(-1)[:1], lv]).to(total.dtype)
        return total, parts, out.transform


@dataclass
class TrainResult:
    """What :meth:`Trainer.fit` did.

    Attributes:
        step: steps completed in the whole run.
        total_steps: ``schedule.steps``.
        stopped_by: ``"done"``, ``"max_steps"``, ``"max_minutes"`` or ``"signal"``.
        run_dir: the run folder.
        checkpoint: the last training checkpoint written (``checkpoints/last.pt``).
        export: the exported ``lidarreg.save_model`` file.
        metrics: the last logged record.
        seconds_per_step: mean wall time of the steps of this call.
    """

    step: int
    total_steps: int
    stopped_by: str
    run_dir: Path
    checkpoint: Path | None = None
    export: Path | None = None
    metrics: dict[str, float] = field(default_factory=dict)
    seconds_per_step: float = float("nan")

    @property
    def finished(self) -> bool:
        return self.step >= self.total_steps

    def to_dict(self) -> dict[str, Any]:
        return {"step": self.step, "total_steps": self.total_steps, "finished": self.finished,
                "stopped_by": self.stopped_by, "run_dir": str(self.run_dir),
                "checkpoint": str(self.checkpoint) if self.checkpoint else None,
                "export": str(self.export) if self.export else None, "metrics": self.metrics,
                "seconds_per_step": self.seconds_per_step if math.isfinite(self.seconds_per_step) else None}


class Trainer:
    """One process of a training run (see the module docstring).

    Args:
        config: the run.
        resume: continue from ``<run_dir>/checkpoints/last.pt``. Without it the run folder
            must not hold a checkpoint yet.
        run_dir: the run folder (default: ``config.checkpoint.dir``).
        progress: show the progress bar (default: ``config.logging.progress``).

    Raises:
        ConfigError: a config that cannot run here (bad data source, batch not divisible by
            the number of processes, nothing to resume, a run already there, ...).
    """

    def __init__(self, config: TrainConfig, *, resume: bool = False, run_dir: str | os.PathLike | None = None,
                 progress: bool | None = None) -> None:
        from ..models.checkpoint import CheckpointError, load_model

        self.config = config
        self.run_dir = Path(run_dir if run_dir is not None else config.checkpoint.dir)
        self.progress = config.logging.progress if progress is None else progress
        rt = config.runtime
        self._saved_globals = (torch.are_deterministic_algorithms_enabled(),
                               torch.is_deterministic_algorithms_warn_only_enabled(),
                               torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark,
                               torch.get_num_threads())
        self._setup_distributed()
        if rt.threads is not None:
            torch.set_num_threads(rt.threads)
        if rt.keep_freed_memory:
            keep_freed_memory()
        if rt.deterministic:
            os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
            torch.use_deterministic_algorithms(True, warn_only=True)
            torch.backends.cudnn.deterministic = True
            torch.backends.cudnn.benchmark = False
        self._seed_everything(rt.seed)

        # the model (initial weights seeded by runtime.seed, the same on every rank)
        self.model_config = config.model.check()  # the typed config of a recipe, else None
        self.model = config.model.build()
        self.model_sensor = model_sensor(self.model)
        if config.model.init:
            try:
                init = load_model(config.model.init)
            except (FileNotFoundError, CheckpointError) as exc:
                raise ConfigError(f"model.init: {exc}") from None
            try:
                if config.model.init_partial:
                    self._load_partial(init.state_dict())
                else:
                    self.model.load_state_dict(init.state_dict(), strict=True)
            except RuntimeError as exc:
                raise ConfigError(f"model.init: {config.model.init} does not fit model {config.model.name}: "
                                  f"{str(exc).splitlines()[0]}") from None
        self.model.to(self.device).train()
        self.schedule_start = self._schedule_start()
        frozen = freeze_except(self.model, config.optim.train_only)
        self.module: nn.Module = _LossModule(self.model, frozen)
        if self.world_size > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP

            ids = [self.device.index] if self.device.type == "cuda" else None
            self.module = DDP(self.module, device_ids=ids, find_unused_parameters=rt.find_unused_parameters)

        # optimisation
        o = config.optim
        self.optimizer = torch.optim.Adam([p for p in self.model.parameters() if p.requires_grad], lr=o.lr, betas=o.betas, eps=o.eps,
                                          weight_decay=o.weight_decay)
        start = self.schedule_start
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: learning_rate(start + s, config) / config.optim.lr)
        self.amp_dtype = self._amp_dtype()
        self.scaler = torch.amp.GradScaler("cuda") if self.amp_dtype == torch.float16 else None

        # data
        try:
            pairs = build_pairs(config.data, self.model_sensor)
        except (FileNotFoundError, ValueError) as exc:
            raise ConfigError(f"data: {exc}") from None
        self.pairs = pairs
        self.dataset = AugmentedPairs(pairs, config.data.augment, config.schedule.stages, self.schedule_start)
        self.validator = None
        v = config.validation
        if v.every and self.is_main:
            from .data import simulator_sensor
            from .validation import Validator

            sensor = simulator_sensor(v.sensor if v.sensor is not None else config.data.simulator.sensor,
                                      self.model_sensor)
            cache = v.cache_dir if v.cache_dir is not None else config.data.simulator.cache_dir
            self.validator = Validator(v, sensor, cache)
        self.best: dict[str, Any] | None = None
        try:
            self.sampler = StepSampler(len(pairs), config.data.batch_size, rt.seed, 0, config.schedule.steps,
                                       rank=self.rank, world_size=self.world_size, shuffle=config.data.shuffle)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None

        # state
        self.step = 0
        self._window = torch.zeros(len(METRICS), dtype=torch.float64)
        self._window_steps = 0
        self._last_record: dict[str, float] = {}
        self._stop_signal = False
        self._writer = None
        ckpt = self.checkpoint_dir / "last.pt"
        if resume:
            if not ckpt.exists():
                raise ConfigError(f"nothing to resume in {self.run_dir} (no {ckpt.relative_to(self.run_dir)}); "
                                  "run without --resume to start")
            self.load_state(load_checkpoint(ckpt))
        elif ckpt.exists():
            raise ConfigError(f"{self.run_dir} already holds a run (checkpoint at step "
                              f"{load_checkpoint(ckpt)['step']}); pass --resume to continue it, or choose "
                              "another checkpoint.dir / --out")

    # ------------------------------------------------------------------ set-up
    @property
    def is_main(self) -> bool:
        """Rank 0: the process that logs and writes files."""
        return self.rank == 0

    @property
    def checkpoint_dir(self) -> Path:
        return self.run_dir / "checkpoints"

    def _setup_distributed(self) -> None:
        import torch.distributed as dist

        world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        self.world_size = world
        dev = self.config.runtime.device
        if dev == "auto":
            dev = f"cuda:{self.local_rank}" if torch.cuda.is_available() else "cpu"
        elif dev == "cuda":
            dev = f"cuda:{self.local_rank}"
        if dev.startswith("cuda") and not torch.cuda.is_available():
            raise ConfigError(f"runtime.device is {self.config.runtime.device!r} but CUDA is not available")
        self.device = torch.device(dev)
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device)
        self._owns_group = False
        if world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
            self._owns_group = True
        if world > 1:
            self.rank, self.world_size = dist.get_rank(), dist.get_world_size()

    def _amp_dtype(self) -> torch.dtype | None:
        amp = self.config.runtime.amp
        if amp == "off":
            return None
        if self.device.type != "cuda":
            if self.is_main:
                warnings.warn(f"runtime.amp is {amp!r} but the device is {self.device}: AMP is used on CUDA only",
                              stacklevel=3)
            return None
        if amp == "bf16" and not torch.cuda.is_bf16_supported():
            raise ConfigError("runtime.amp is 'bf16' but this GPU does not support bfloat16; use 'fp16'")
        return torch.bfloat16 if amp == "bf16" else torch.float16

    def _seed_everything(self, seed: int) -> None:
        torch.manual_seed(seed)
        np.random.seed(seed & 0xFFFFFFFF)
        random.seed(seed)

    def _seed_model(self, step: int) -> None:
        """Reseed the global torch generator (stochastic depth, dropout) for one step and rank."""
        s = step_seed(self.config.runtime.seed, STREAM_MODEL, step, self.rank).generate_state(2, np.uint64)
        torch.manual_seed(int(s[0] >> np.uint64(1)))

    def _load_partial(self, tensors: dict[str, Tensor]) -> None:
        own = self.model.state_dict()
        fits = {k: v for k, v in tensors.items() if k in own and own[k].shape == v.shape}
        self.model.load_state_dict(fits, strict=False)
        fresh = sorted(set(own) - set(fits))
        skipped = sorted(set(tensors) - set(fits))
        if (fresh or skipped) and self.is_main:
            warnings.warn(f"model.init loaded {len(fits)} of {len(own)} tensors; initialised afresh: "
                          f"{', '.join(fresh) or 'none'}; not used from the checkpoint: {', '.join(skipped) or 'none'}",
                          stacklevel=3)

    def _schedule_start(self) -> int:
        """``schedule.start``, or the schedule step recorded in ``model.init`` (0 without one)."""
        start = self.config.schedule.start
        if start is not None:
            return int(start)
        if not self.config.model.init:
            return 0
        from safetensors import safe_open

        with safe_open(str(self.config.model.init), framework="pt", device="cpu") as f:
            meta = f.metadata() or {}
        try:
            return int(meta.get("schedule_step", meta.get("train_step", 0)))
        except ValueError:
            return 0

    @property
    def schedule_step(self) -> int:
        """The step on the schedule's clock (``schedule_start`` + the steps of this run)."""
        return self.schedule_start + self.step

    # --------------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        """The checkpoint of this moment (collective in DDP: every rank's RNG states are gathered)."""
        rng = [_rng_state()]
        if self.world_size > 1:
            import torch.distributed as dist

            rng = [None] * self.world_size
            dist.all_gather_object(rng, _rng_state())
        import lidarreg

        return {
            "step": self.step,
            "model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "model_name": self._spec().name,
            "model_kwargs": json.dumps(self._spec_kwargs()),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict() if self.scaler is not None else None,
            "sampler": {**self.sampler.position(self.step), "length": self.sampler.length,
                        "batch": self.sampler.batch, "world_size": self.world_size},
            "window": {"sums": self._window.clone(), "steps": self._window_steps},
            "schedule_start": self.schedule_start,
            "best": json.dumps(self.best) if self.best is not None else "",
            "rng": rng,
            "config": self.config.to_dict(),
            "lidarreg_version": lidarreg.__version__,
            "torch_version": str(torch.__version__),
        }

    def load_state(self, state: dict[str, Any]) -> None:
        """Restore a checkpoint of :meth:`state_dict` (checks that it belongs to this run)."""
        saved = _completed(state["config"])
        now = self.config.to_dict()
        if saved["model"] != now["model"]:
            raise ConfigError("the checkpoint was written for another model section: "
                              f"{saved['model']} vs {now['model']} (start a new run folder)")
        old_kwargs, new_kwargs = self._saved_kwargs(state), self._spec_kwargs()
        if old_kwargs != new_kwargs:
            # a field the network gained since (at its default: the same network) does not end the
            # run; a value that differs does
            if not (isinstance(old_kwargs, dict) and isinstance(new_kwargs, dict)):
                raise ConfigError("the checkpoint was written for another network (start a new run folder)")
            differ = sorted(k for k in old_kwargs.keys() & new_kwargs.keys() if old_kwargs[k] != new_kwargs[k])
            gone = sorted(old_kwargs.keys() - new_kwargs.keys())
            if differ or gone:
                raise ConfigError("the checkpoint was written for another network: "
                                  + ", ".join([f"{k}: {old_kwargs[k]!r} -> {new_kwargs[k]!r}" for k in differ]
                                              + [f"{k}: no longer a field" for k in gone])
                                  + " (start a new run folder)")
            if self.is_main:
                warnings.warn("resuming a network that has gained fields since, at their defaults: "
                              + ", ".join(sorted(new_kwargs.keys() - old_kwargs.keys())), stacklevel=2)
        if saved["data"] != now["data"] or saved["runtime"]["seed"] != now["runtime"]["seed"]:
            changed = _changed(saved, now)
            data_changes = [k for k in changed if k.startswith("data.") and k not in _HARMLESS]
            if data_changes or saved["runtime"]["seed"] != now["runtime"]["seed"]:
                raise ConfigError("the checkpoint was written with other data / seed settings "
                                  f"({', '.join(data_changes or ['runtime.seed'])}); resuming would not continue "
                                  "the same run")
        changed = [k for k in _changed(saved, now) if not k.startswith(("logging.", "checkpoint."))]
        if changed and self.is_main:
            warnings.warn(f"resuming with changed settings: {', '.join(changed)}", stacklevel=2)
        pos = state["sampler"]
        if pos["length"] != self.sampler.length:
            raise ConfigError(f"the checkpoint's data had {pos['length']} pairs, this config has {self.sampler.length}")
        self.model.load_state_dict(state["model"], strict=True)
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        if self.scaler is not None and state.get("scaler"):
            self.scaler.load_state_dict(state["scaler"])
        self.step = int(state["step"])
        if int(state.get("schedule_start", self.schedule_start)) != self.schedule_start:
            raise ConfigError(f"the checkpoint's schedule started at step {state['schedule_start']}, this run's at "
                              f"{self.schedule_start} (set schedule.start: {state['schedule_start']})")
        self.best = json.loads(state["best"]) if state.get("best") else None
        self._window = state["window"]["sums"].clone().to(torch.float64)
        self._window_steps = int(state["window"]["steps"])
        rng = state["rng"]
        if len(rng) == self.world_size:
            _set_rng_state(rng[self.rank])
        elif self.is_main:
            warnings.warn(f"the checkpoint has the RNG states of {len(rng)} processes, this run has "
                          f"{self.world_size}: the global RNGs start from rank 0's (the data and the model's "
                          "dropout are seeded per step and do not depend on them)", stacklevel=2)
            _set_rng_state(rng[0])

    def save(self) -> Path | None:
        """Write ``checkpoints/last.pt`` (and every ``checkpoint.every`` steps a numbered copy,
        keeping ``checkpoint.keep``). Collective in DDP; only rank 0 writes."""
        state = self.state_dict()
        if not self.is_main:
            return None
        last = save_checkpoint(state, self.checkpoint_dir / "last.pt")
        k = self.config.checkpoint
        if k.keep > 0 and self.step % k.every == 0:
            save_checkpoint(state, self.checkpoint_dir / f"step_{self.step:08d}.pt")
            numbered = sorted(self.checkpoint_dir.glob("step_*.pt"))
            for old in numbered[:-k.keep]:
                old.unlink(missing_ok=True)
        return last

    def _spec(self):
        """What the exported checkpoint records: the model's name and keyword arguments."""
        from ..models.registry import ModelSpec, model_spec

        hook = getattr(self.model, "checkpoint_spec", None)
        spec = hook() if callable(hook) else model_spec(self.model)
        return spec if spec is not None else ModelSpec(self.config.model.name, dict(self.config.model.overrides))

    def _spec_kwargs(self) -> Any:
        return json.loads(json.dumps(self._spec().kwargs, default=_json_default))

    @staticmethod
    def _saved_kwargs(state: dict[str, Any]) -> Any:
        if "model_kwargs" in state:
            return json.loads(state["model_kwargs"])
        return state.get("model_config")  # a checkpoint of an earlier version: the RegFormerConfig dict

    def export(self) -> Path | None:
        """Write the model as a plain ``lidarreg.save_model`` checkpoint (rank 0)."""
        if not self.is_main:
            return None
        from ..models.checkpoint import save_model

        path = self.run_dir / self.config.checkpoint.export
        return save_model(self.model, path, extra=self._export_meta())

    def _export_meta(self) -> dict[str, str]:
        return {"train_step": str(self.step), "train_steps": str(self.config.schedule.steps),
                "schedule_step": str(self.schedule_step)}

    def validate(self) -> dict[str, Any] | None:
        """Score the model on the validation drives (rank 0, ``validation.every`` > 0); log the result
        (``metrics.jsonl``: a record with ``"val"``; TensorBoard: ``val/*``) and export a new best
        model to ``<dir>/best.safetensors`` (its result in ``best.json``)."""
        if self.validator is None:
            return None
        from ..models.checkpoint import save_model

        from .validation import as_scalars, is_better

        t0 = time.monotonic()
        res = self.validator(self.model)
        res["seconds"] = time.monotonic() - t0
        rec = {"step": self.step, "schedule_step": self.schedule_step, "val": res}
        if is_better(res, self.best):
            self.best = {"step": self.step, "schedule_step": self.schedule_step, **res}
            save_model(self.model, self.run_dir / "best.safetensors", extra=self._export_meta())
            (self.run_dir / "best.json").write_text(json.dumps(self.best, indent=2) + "\n")
            rec["best"] = True
        if hasattr(self, "_metrics_path"):
            with open(self._metrics_path, "a") as f:
                f.write(json.dumps(rec) + "\n")
        if self._writer is not None:
            for k, v in as_scalars(res).items():
                self._writer.add_scalar(f"val/{k}", v, self.step)
            self._writer.flush()
        return res

    # ---------------------------------------------------------------------- data
    def batch(self, step: int):
        """This rank's batch of global step ``step``: (sources, targets, (B, 4, 4) T), without a loader."""
        return collate([self.dataset[key] for key in self.sampler.batch_of(step)])

    def _loader(self, start: int, stop: int):
        d = self.config.data
        sampler = StepSampler(self.sampler.length, d.batch_size, self.config.runtime.seed, start, stop,
                              rank=self.rank, world_size=self.world_size, shuffle=d.shuffle)
        return torch.utils.data.DataLoader(self.dataset, batch_sampler=sampler, num_workers=d.num_workers,
                                           collate_fn=collate, pin_memory=self.device.type == "cuda",
                                           worker_init_fn=_worker_init if d.num_workers else None)

    # ---------------------------------------------------------------------- step
    def _autocast(self):
        if self.amp_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=self.amp_dtype)

    def forward_backward(self, batch, step: int) -> Tensor:
        """Forward and backward of one batch (gradients in ``.grad``, averaged over the ranks in DDP).

        Returns the local metrics (float64 vector in :data:`METRICS` order; grad_norm, skipped: 0).
        """
        from lidarreg.geometry import rre_deg, rte

        src, tgt, T = batch
        nb = self.device.type == "cuda"
        src = [s.to(self.device, non_blocking=nb) for s in src]
        tgt = [t.to(self.device, non_blocking=nb) for t in tgt]
        T = T.to(self.device, non_blocking=nb)
        self._seed_model(step)
        self.optimizer.zero_grad(set_to_none=True)
        with self._autocast():
            total, parts, transform = self.module(src, tgt, T)
        (self.scaler.scale(total) if self.scaler is not None else total).backward()
        with torch.no_grad():
            Tp, Tg = transform.detach().float(), T.float()
            nan = torch.full((), float("nan"))
            p = parts.detach().float().cpu() if parts.numel() == 6 else torch.full((6,), float("nan"))
            k_t, k_r = _loss_weights(self.model)
            m = [total.detach().float(), *p, rte(Tp[:, :3, 3], Tg[:, :3, 3]).mean(),
                 rre_deg(Tp[:, :3, :3], Tg[:, :3, :3]).mean(), torch.zeros(()),
                 k_t.detach().float() if k_t is not None else nan, k_r.detach().float() if k_r is not None else nan,
                 torch.zeros(())]
            return torch.stack([x.cpu().to(torch.float64).reshape(()) for x in m])

    def _update(self) -> tuple[float, bool]:
        """Clip, step the optimizer and the scheduler; returns (grad norm, skipped)."""
        params = [p for p in self.model.parameters() if p.grad is not None]
        if self.scaler is not None:
            self.scaler.unscale_(self.optimizer)
        clip = self.config.optim.grad_clip_norm
        norm = torch.nn.utils.clip_grad_norm_(params, clip if clip is not None else float("inf"))
        finite = bool(torch.isfinite(norm))
        if self.scaler is not None:
            self.scaler.step(self.optimizer)  # skips the step itself on inf / NaN gradients
            self.scaler.update()
        elif finite:
            self.optimizer.step()
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r"Detected call of `lr_scheduler.step\(\)` before")
            self.scheduler.step()
        return float(norm), not finite

    def train_step(self, batch) -> Tensor:
        """One optimisation step on this rank's part of step ``self.step``; returns the local metrics."""
        m = self.forward_backward(batch, self.step)
        norm, skipped = self._update()
        m[METRICS.index("grad_norm")] = norm
        m[METRICS.index("skipped")] = float(skipped)
        self.step += 1
        return m

    def _reduce(self, metrics: Tensor, stop: bool) -> tuple[Tensor, bool]:
        """Mean of the metrics over the ranks, and whether any rank wants to stop (one collective)."""
        if self.world_size == 1:
            return metrics, stop
        import torch.distributed as dist

        v = torch.cat([metrics, torch.tensor([float(stop)], dtype=torch.float64)])
        v = v.to(self.device) if self.device.type == "cuda" else v
        dist.all_reduce(v)
        v = v.cpu()
        return v[:-1] / self.world_size, bool(v[-1] > 0)

    # ----------------------------------------------------------------------- fit
    def fit(self, max_steps: int | None = None, max_minutes: float | None = None) -> TrainResult:
        """Train until ``schedule.steps``, or until ``max_steps`` more steps / ``max_minutes`` of this
        call / SIGINT / SIGTERM; then write a checkpoint and the exported model."""
        total = self.config.schedule.steps
        stop_at = total if max_steps is None else min(total, self.step + int(max_steps))
        if self.is_main:
            self._open_logs()
        result = TrainResult(step=self.step, total_steps=total, stopped_by="done", run_dir=self.run_dir)
        bar = self._bar(stop_at)
        t0 = time.monotonic()
        start_step = self.step
        stopped_by = "done" if stop_at == total else "max_steps"
        old_handlers = self._install_signal_handlers()
        try:
            if self.step == 0 and self.config.validation.every:
                self.validate()  # the start of the learning curve
            if self.step < stop_at:
                for batch in self._loader(self.step, stop_at):
                    local = self.train_step(batch)
                    want_stop = self._stop_signal or (
                        max_minutes is not None and time.monotonic() - t0 >= 60.0 * max_minutes)
                    metrics, stop = self._reduce(local, want_stop)
                    self._window += metrics
                    self._window_steps += 1
                    if self.step % self.config.logging.every == 0 or self.step == total:
                        self._log()
                    if bar is not None:
                        bar.update(1)
                        lr = learning_rate(self.schedule_step - 1, self.config)
                        bar.set_postfix(loss=f"{float(metrics[0]):.3f}", lr=f"{lr:.2e}")
                    last = self.step == stop_at
                    every = self.config.validation.every
                    if every and (self.step % every == 0 or self.step == total):
                        self.validate()
                    if stop or last or self.step % self.config.checkpoint.every == 0:
                        result.checkpoint = self.save() or result.checkpoint
                    if stop and not last:
                        stopped_by = "signal" if self._stop_signal else "max_minutes"
                        break
            else:
                result.checkpoint = self.save()
            result.export = self.export()
        finally:
            self._restore_signal_handlers(old_handlers)
            if bar is not None:
                bar.close()
            self._close_logs()
        steps_done = self.step - start_step
        result.step = self.step
        result.stopped_by = stopped_by if self.step < total else "done"
        result.metrics = dict(self._last_record)
        result.seconds_per_step = (time.monotonic() - t0) / steps_done if steps_done else float("nan")
        return result

    def close(self) -> None:
        """Leave the process group (if this trainer created it) and restore the global torch
        settings it changed (deterministic algorithms, cuDNN flags, threads)."""
        self._close_logs()
        if self._owns_group:
            import torch.distributed as dist

            dist.destroy_process_group()
            self._owns_group = False
        det, warn_only, cudnn_det, cudnn_bench, threads = self._saved_globals
        torch.use_deterministic_algorithms(det, warn_only=warn_only)
        torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = cudnn_det, cudnn_bench
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)

    def __enter__(self) -> "Trainer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------- signals
    def _install_signal_handlers(self):
        import threading

        if threading.current_thread() is not threading.main_thread():
            return {}

        def handler(signum, frame):  # noqa: ARG001
            if self._stop_signal:  # a second signal: stop now
                raise KeyboardInterrupt
            self._stop_signal = True
            if self.is_main:
                print(f"\nsignal {signum}: stopping after this step (checkpoint written); send it again to abort",
                      flush=True)

        old = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, handler)
        return old

    @staticmethod
    def _restore_signal_handlers(old) -> None:
        for sig, h in old.items():
            signal.signal(sig, h)

    # ------------------------------------------------------------------- logging
    def _open_logs(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        dump_config(self.config, self.run_dir / "config.yaml")
        self._metrics_path = self.run_dir / "metrics.jsonl"
        _truncate_jsonl(self._metrics_path, self.step)
        self._metrics_path.touch()
        self._writer = None
        if self.config.logging.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                warnings.warn("tensorboard is not installed (pip install tensorboard): metrics go to "
                              f"{self._metrics_path} only", stacklevel=3)
            else:
                # on resume, drop the events a dead run logged after the checkpoint (steps > self.step)
                self._writer = SummaryWriter(str(self.run_dir / "tensorboard"),
                                             purge_step=self.step + 1 if self.step else None)

    def _close_logs(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def _log(self) -> None:
        n = max(self._window_steps, 1)
        mean = (self._window / n).tolist()
        rec: dict[str, Any] = {"step": self.step}
        for k, v in zip(METRICS, mean):
            if math.isnan(v) and k in OPTIONAL_METRICS:
                continue  # a model whose loss has no per-level parts or no learnable weights
            rec[k] = v * n if k == "skipped" else v
        rec["lr"] = learning_rate(self.schedule_step - 1, self.config)
        rec["steps"] = self._window_steps
        self._window.zero_()
        self._window_steps = 0
        self._last_record = rec
        if not self.is_main:
            return
        with open(self._metrics_path, "a") as f:
            f.write(json.dumps(rec) + "\n")
        if self._writer is not None:
            for k, v in rec.items():
                if k not in ("step", "steps"):
                    tag = f"train/{k}" if k not in ("l0", "l1", "l2", "l3") else f"train/loss_level{k[1]}"
                    self._writer.add_scalar(tag, v, self.step)
            self._writer.flush()

    def _bar(self, stop_at: int):
        if not (self.progress and self.is_main):
            return None
        from tqdm import tqdm

        return tqdm(total=stop_at, initial=self.step, unit="step", desc=f"train {self.config.model.name}",
                    dynamic_ncols=True)


def _worker_init(worker_id: int) -> None:  # noqa: ARG001
    """DataLoader workers leave Ctrl-C to the training process (which stops after the step)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


#: data settings that may change between chunks of one run (they do not change the pairs)
_HARMLESS = ("data.num_workers", "data.simulator.cache_dir", "data.dataset.root")


def _truncate_jsonl(path: Path, step: int) -> None:
    """Drop the records after ``step`` (written by a run that died after its last checkpoint)."""
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line)["step"] <= step:
                keep.append(line)
        except (ValueError, KeyError, TypeError):
            continue
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    _umask_mode(tmp)
    with os.fdopen(fd, "w") as f:
        f.write("".join(x + "\n" for x in keep))
    os.replace(tmp, path)


def _changed(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _changed(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


def export_training_checkpoint(path: str | os.PathLike, out: str | os.PathLike) -> Path:
    """Write the model of a training checkpoint as a plain ``lidarreg.save_model`` file.

    For taking the weights of a run that is still going (its last or a numbered checkpoint).
    Works for every registered model (and for the checkpoints of earlier versions, which
    stored a RegFormer config).
    """
    from ..models.checkpoint import save_model
    from ..models.registry import create_model

    state = load_checkpoint(path)
    section = state["config"]["model"]
    TrainConfig.from_dict({"model": section}).model.import_modules()
    name = state.get("model_name", section["name"])
    kwargs = Trainer._saved_kwargs(state)
    model = create_model(name, **(kwargs or {}))
    model.load_state_dict(state["model"], strict=True)
    return save_model(model, out, extra={"train_step": str(state["step"])})
