"""The evaluation harness: any method, the same pairs, the same timing and scoring.

A **method** is any callable ``method(source (N, 3+), target (M, 3+), init=None) -> (4, 4)``
returning the source -> target transform (:class:`lidarreg.evaluation.baselines.RegistrationMethod`):
the classical baselines of :mod:`lidarreg.evaluation.baselines` (``gicp``, ``icp``, ``gicp-multiscale``,
``kiss-icp``) or a learned model wrapped by :class:`LearnedMethod`. :func:`get_method` builds
one from a name or a checkpoint path, optionally polished by GICP (``refine="gicp"``:
:class:`lidarreg.evaluation.baselines.Refined`, the ``--refine gicp`` of the commands).

:func:`evaluate` reads the two scans of every pair, calls the method **from the identity**
(``init=None``, every method alike), times only that call (``time.perf_counter``; reading
the files is excluded), and scores the estimate against the pair's ground truth with
:mod:`lidarreg.evaluation.metrics` (RTE, RRE, RR over N, means over successful **and** all pairs,
per-sequence rows). Every estimate carries a confidence
(:func:`lidarreg.evaluation.baselines.estimate`: the network's own, else the pose scored by
:func:`~lidarreg.evaluation.baselines.score_pose`, untimed), summarised by the AUROC of the
confidence against success and the shares of successes and failures accepted.

Pairs come from a protocol of :mod:`lidarreg.data.pairs` or a published list
(:func:`parse_protocol`): ``frame-gap:K`` (HRegNet / RegFormer, ``i -> i + K``, ground truth
from the poses), ``min-distance:D`` (each frame with the first one at least ``D`` m away,
chained), ``consecutive``, or ``list:FILE`` (an HRegNet ``.txt`` list or GeoTransformer's
``.pkl``, with their ICP-refined ground truth). Data are KITTI-format sequences
(:func:`open_kitti`: a flat folder as ``lidarreg simulate`` writes, or the official root
with sequence numbers).
"""

from __future__ import annotations

import collections
import math
import os
import time
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .baselines import BASELINES, REFINERS, Estimate, Refined, baseline_name, estimate, make_baseline, make_refiner, score_pose
from .metrics import (ConfidenceSummary, RegistrationSummary, per_sequence_summaries, registration_errors, summarize,
                      summarize_confidence)
from ..data.pairs import Consecutive, FrameGap, MinDistance, Pair, PairProtocol, read_geotransformer_pkl, read_hregnet_list

__all__ = [
    "DataError",
    "EvaluationResult",
    "LearnedMethod",
    "PairRecord",
    "evaluate",
    "evaluate_methods",
    "get_method",
    "open_kitti",
    "parse_protocol",
    "sequence_label",
    "with_sensor",
]


class DataError(ValueError):
    """A problem with the evaluation's data: no pairs, a pair beyond a sequence, an unreadable or empty scan."""


# ------------------------------------------------------------------------------ methods
class LearnedMethod:
    """A learned model behind the harness interface.

    ``method(source, target, init)`` registers the pair with the model: its own
    ``model.register(source, target)`` if it has one, else :func:`lidarreg.register` (any
    network of the model protocol). With an ``init`` the source is first moved by it and the
    result composed, ``T = register(init . source, target) @ init``.

    Args:
        model: a network of the model protocol (``docs/models.md``), or anything with
            ``register(source, target) -> (4, 4)``.
        name: label in reports.
    """

    uses_init = False

    def __init__(self, model: Any, name: str = "model") -> None:
        self.model = model
        self.name = name

    def estimate(self, source: np.ndarray, target: np.ndarray, init: np.ndarray | None = None) -> Estimate:
        """The model's pose and confidence (:class:`lidarreg.evaluation.baselines.Estimate`): the
        confidence and acceptance the network reports (``output.confidence``), or for a network
        without one (or a model with its own ``register``), its pose scored by
        :func:`lidarreg.evaluation.baselines.score_pose`."""
        from .baselines import check_init

        src = np.asarray(source)
        tgt = np.asarray(target)
        for what, a in (("source", src), ("target", tgt)):
            if a.ndim != 2 or a.shape[1] < 3:
                raise ValueError(f"{what}: expected an (N, >=3) array of points, got shape {a.shape}")
            if a.shape[0] == 0:
                raise ValueError(f"{what}: no points")
        src = np.ascontiguousarray(src[:, :3], dtype=np.float32)
        tgt = np.ascontiguousarray(tgt[:, :3], dtype=np.float32)
        T0 = None if init is None else check_init(init)
        if T0 is not None:
            src = (src.astype(np.float64) @ T0[:3, :3].T + T0[:3, 3]).astype(np.float32)
        import torch

        from ..models.protocol import RegistrationModel, register_output

        own = getattr(self.model, "register", None)
        conf = accepted = None
        with torch.inference_mode():
            if callable(own) and not isinstance(self.model, RegistrationModel):
                T = own(src, tgt)
            else:  # the protocol's output, with the network's confidence where it reports one
                out = register_output(self.model, src, tgt)
                T = out.transform[0]
                if out.confidence is not None:
                    conf = float(out.confidence[0])
                    accepted = bool(out.accepted[0]) if out.accepted is not None else None
        T = np.asarray(T.detach().cpu().numpy() if hasattr(T, "detach") else T, dtype=np.float64)
        if conf is None or accepted is None:
            scored = score_pose(src, tgt, T)
            conf, accepted = scored.confidence, scored.accepted
        return Estimate(T @ T0 if T0 is not None else T, conf, accepted)

    def __call__(self, source: np.ndarray, target: np.ndarray, init: np.ndarray | None = None) -> np.ndarray:
        """(N, 3+) source, (M, 3+) target, optional (4, 4) init -> (4, 4) float64 source -> target."""
        return self.estimate(source, target, init).transform


def with_sensor(model: Any, sensor: str) -> Any:
    """The same weights in the model built for another sensor preset (a registered model whose
    builder takes ``sensor``: the weights do not depend on the sensor, the projection does)."""
    from ..models.registry import create_model, model_spec

    spec = model_spec(model)
    hook = getattr(model, "checkpoint_spec", None)
    if callable(hook):
        spec = hook()
    if spec is None:
        raise ValueError(f"--sensor needs a registered model (built by lidarreg.create_model), not a {type(model).__name__}")
    try:
        new = create_model(spec.name, **{**spec.kwargs, "sensor": sensor})
    except TypeError as exc:
        raise ValueError(f"model {spec.name} does not take a sensor: {exc}") from None
    new.load_state_dict(model.state_dict(), strict=True)
    return new.eval()


def get_method(
    spec: str | None = None,
    *,
    model: str | None = None,
    checkpoint: str | os.PathLike[str] | None = None,
    sensor: str | None = None,
    refine: str | None = None,
    **baseline_kwargs: Any,
) -> Any:
    """Build a harness method.

    At most one of ``spec``, ``model``, ``checkpoint`` may be given:

    * ``spec``: ``"gicp"``, ``"icp"``, ``"gicp-multiscale"``, ``"kiss-icp"`` (:mod:`lidarreg.evaluation.baselines`),
      ``"pretrained"`` (the default registered weights: the bundled RegFormer++), the name of
      registered weights (:func:`lidarreg.list_pretrained`), a registered model name
      (:func:`lidarreg.list_models`), or the path of a checkpoint file;
    * ``model``: the name of registered weights or of a registered model (a model name builds a
      **randomly initialised** network, with a warning: for smoke tests and benchmarks);
    * ``checkpoint``: a checkpoint written by :func:`lidarreg.save_model`;
    * nothing: the default weights.

    Args:
        sensor: for learned models, a sensor preset to run the network on (the weights are
            the same for every sensor; the projection changes).
        refine: ``None`` or ``"none"`` (the method alone), or ``"gicp"``: the method's estimate
            polished by GICP started from it (:func:`lidarreg.evaluation.baselines.make_refiner`), a
            :class:`lidarreg.evaluation.baselines.Refined` named ``"<method> + gicp"``.
        baseline_kwargs: passed to the baseline's class.

    Raises:
        FileNotFoundError: a missing checkpoint, or the bundled weights are not shipped.
        ValueError: an unknown name or refiner, or several of ``spec``, ``model``, ``checkpoint``.
        ImportError: ``kiss-icp`` without the kiss-icp package.
    """
    given = [x for x in (spec, model, checkpoint) if x is not None]
    if len(given) > 1:
        raise ValueError("give only one of a method, --model and --checkpoint")
    if refine is not None and refine != "none" and refine not in REFINERS:
        raise ValueError(f"unknown refiner {refine!r}; expected none or one of {', '.join(REFINERS)}")
    method = _base_method(spec, model, checkpoint, sensor, baseline_kwargs)
    if refine is None or refine == "none":
        return method
    return Refined(method, make_refiner(refine))


def _base_method(spec: str | None, model: str | None, checkpoint: Any, sensor: str | None,
                 baseline_kwargs: dict[str, Any]) -> Any:
    """:func:`get_method` without the refiner."""
    if baseline_name(spec) is not None:
        return make_baseline(spec, **baseline_kwargs)
    from ..models import checkpoint as ckpt
    from ..models import registry

    if spec is not None:
        if spec in ("pretrained", "bundled") or spec in registry.list_pretrained() or registry.is_model(spec):
            model = None if spec in ("pretrained", "bundled") else spec
        elif Path(spec).suffix in (".safetensors", ".pt", ".pth") or os.sep in spec or Path(spec).exists():
            checkpoint = spec
        else:
            raise ValueError(
                f"unknown method {spec!r}: expected one of {', '.join(BASELINES)}, 'pretrained', a model "
                f"({', '.join(registry.list_models())}) or a checkpoint path"
            )
    if checkpoint is not None:
        net = ckpt.load_model(checkpoint).eval()
        name = Path(checkpoint).name
    elif model is not None:
        if model in registry.list_pretrained():
            net = registry.load_pretrained(model)
        elif registry.is_model(model):
            warnings.warn(f"{model} is built with random weights (no checkpoint given)", stacklevel=3)
            net = registry.create_model(model).eval()
        else:
            raise ValueError(
                f"unknown model {model!r}; pretrained: {', '.join(registry.list_pretrained()) or 'none'}; "
                f"models: {', '.join(registry.list_models())}"
            )
        name = model
    else:
        net = registry.load_pretrained()
        name = "pretrained"
    if sensor is not None:
        net = with_sensor(net, sensor)
    return LearnedMethod(net, name)


# ------------------------------------------------------------------------------ data
def _method_name(method: Any) -> str:
    return str(getattr(method, "name", None) or getattr(method, "__name__", None) or type(method).__name__)


def sequence_label(value: Any) -> str:
    """``8``, ``"8"``, ``"08"`` -> ``"08"`` (KITTI numbering); other labels unchanged."""
    if isinstance(value, (int, np.integer)) or (isinstance(value, str) and value.isdigit()):
        return f"{int(value):02d}"
    return str(value)


def open_kitti(
    data: str | os.PathLike[str], sequences: Sequence[Any] | None = None
) -> dict[str, Any]:
    """KITTI-format sequences by label.

    * ``data/velodyne`` exists (a flat folder, as ``lidarreg simulate`` writes): one
      sequence, labelled by ``sequences[0]`` if given (so that a pair list's sequence
      number matches) else by the folder's name.
    * ``data/sequences`` exists (the official root): one :class:`KITTIOdometry` per label
      of ``sequences`` (required).

    Raises:
        FileNotFoundError: neither layout.
        ValueError: a root without ``sequences``, or several labels for a flat folder.
    """
    from ..data.datasets import KITTIOdometry

    root = Path(os.fspath(data))
    if (root / "velodyne").is_dir():
        if sequences is not None and len(sequences) > 1:
            raise ValueError(f"{root} is one sequence (it has velodyne/), but {len(sequences)} sequences were asked for")
        label = sequence_label(sequences[0]) if sequences else root.name
        return {label: KITTIOdometry(root)}
    if (root / "sequences").is_dir():
        if not sequences:
            found = sorted(p.name for p in (root / "sequences").iterdir() if (p / "velodyne").is_dir())
            raise ValueError(f"{root} is a KITTI root: name the sequence(s) to use (found {', '.join(found) or 'none'})")
        return {sequence_label(s): KITTIOdometry(root, sequence_label(s)) for s in sequences}
    if not root.exists():
        raise FileNotFoundError(f"no such folder: {root}")
    raise FileNotFoundError(
        f"{root} is not a KITTI sequence: expected {root / 'velodyne'} (a sequence folder) "
        f"or {root / 'sequences'} (the KITTI odometry root)"
    )


def parse_protocol(spec: str) -> PairProtocol | list[Pair]:
    """``frame-gap:K``, ``min-distance:D``, ``consecutive`` or ``list:FILE`` (``.txt`` HRegNet,
    ``.pkl`` GeoTransformer) -> a protocol of :mod:`lidarreg.data.pairs` or the list's pairs."""
    name, _, arg = str(spec).partition(":")
    name = name.strip().lower().replace("_", "-")
    try:
        if name == "frame-gap":
            return FrameGap(int(arg) if arg else 10)
        if name == "min-distance":
            return MinDistance(float(arg) if arg else 10.0)
    except ValueError as exc:
        raise ValueError(f"protocol {spec!r}: {exc}") from None
    if name == "consecutive":
        return Consecutive()
    if name == "list":
        if not arg:
            raise ValueError("protocol list:FILE needs a file")
        path = Path(arg)
        if not path.exists():
            raise FileNotFoundError(f"pair list not found: {path}")
        if path.suffix == ".pkl":
            import pickle

            try:
                return read_geotransformer_pkl(path)
            except (pickle.UnpicklingError, EOFError) as exc:
                raise ValueError(f"{path}: not a GeoTransformer pair list: {exc}") from None
        return read_hregnet_list(path)
    raise ValueError(f"unknown protocol {spec!r}: expected frame-gap:K, min-distance:D, consecutive or list:FILE")


# ----------------------------------------------------------------------------- results
@dataclass(frozen=True)
class PairRecord:
    """One evaluated pair: labels, errors (m, degrees), the method's time (s), the estimate, its
    confidence in [0, 1] and whether it was accepted."""

    sequence: str
    source_index: int
    target_index: int
    rte: float
    rre: float
    seconds: float
    success: bool
    transform: np.ndarray = field(repr=False)
    confidence: float = float("nan")
    accepted: bool = False


@dataclass(frozen=True)
class EvaluationResult:
    """What :func:`evaluate` returns.

    Attributes:
        method: the method's name; protocol: a description of the pairs.
        records: one :class:`PairRecord` per pair, in evaluation order.
        summary: over all pairs; per_sequence: one summary per sequence label.
        ms_per_pair: mean time of the method's call (ms); seconds_total: their sum.

    :attr:`confidence` summarises the confidence against success (AUROC, the shares of
    successes and failures accepted).
    """

    method: str
    protocol: str
    records: list[PairRecord]
    summary: RegistrationSummary
    per_sequence: dict[str, RegistrationSummary]
    ms_per_pair: float
    seconds_total: float

    @property
    def confidence(self) -> ConfidenceSummary:
        """AUROC of the confidence against success and the shares accepted (:class:`ConfidenceSummary`)."""
        return summarize_confidence([r.confidence for r in self.records], [r.accepted for r in self.records],
                                    [r.success for r in self.records])

    @property
    def rte(self) -> np.ndarray:
        """(N,) RTE (m) per pair."""
        return np.array([r.rte for r in self.records], dtype=np.float64)

    @property
    def rre(self) -> np.ndarray:
        """(N,) RRE (degrees) per pair."""
        return np.array([r.rre for r in self.records], dtype=np.float64)

    def to_dict(self, *, pairs: bool = False) -> dict[str, Any]:
        """JSON-ready: the summary's fields at the top level (``pairs``, ``rr``, ``rte_mean_success``,
        ...), ``ms_per_pair``, ``method``, ``protocol``, ``confidence`` (:attr:`confidence`),
        ``per_sequence``; with ``pairs=True`` also ``per_pair`` rows."""
        out: dict[str, Any] = {"method": self.method, "protocol": self.protocol, **self.summary.to_dict()}
        out["confidence"] = self.confidence.to_dict()
        out["ms_per_pair"] = None if math.isnan(self.ms_per_pair) else self.ms_per_pair
        out["seconds_total"] = self.seconds_total
        out["per_sequence"] = {k: {**v.to_dict(), "ms_per_pair": _ms(self, k)} for k, v in self.per_sequence.items()}
        if pairs:
            out["per_pair"] = [
                {"sequence": r.sequence, "source": r.source_index, "target": r.target_index,
                 "rte": None if math.isnan(r.rte) else r.rte, "rre": None if math.isnan(r.rre) else r.rre,
                 "ms": r.seconds * 1e3, "success": r.success, "confidence": r.confidence, "accepted": r.accepted}
                for r in self.records
            ]
        return out

    def format(self) -> str:
        """The report: the summary, then one row per sequence."""
        lines = [f"method: {self.method}   pairs: {self.protocol}", self.summary.format(), self.confidence.format(),
                 f"time: {self.ms_per_pair:.1f} ms per pair (method only)"]
        if self.per_sequence:
            lines.append("")
            lines.append(f"{'sequence':>10} {'pairs':>6} {'RR %':>7} {'RTE succ':>9} {'RRE succ':>9} "
                         f"{'RTE all':>9} {'RRE all':>9} {'ms/pair':>8}")

            def f(x: float, d: int = 3) -> str:
                return "n/a" if math.isnan(x) else f"{x:.{d}f}"

            for k, s in self.per_sequence.items():
                lines.append(
                    f"{k:>10} {s.pairs:>6} {f(100 * s.rr, 2):>7} {f(s.rte_mean_success):>9} {f(s.rre_mean_success):>9} "
                    f"{f(s.rte_mean_all):>9} {f(s.rre_mean_all):>9} {f(_ms(self, k), 1):>8}"
                )
            lines.append("(RTE in m, RRE in degrees; 'succ' over successful pairs, 'all' over all pairs)")
        return "\n".join(lines)

    def write_csv(self, path: str | os.PathLike[str]) -> Path:
        """Per-pair rows: sequence, source, target, rte_m, rre_deg, ms, success, confidence, accepted,
        then the 12 numbers of the estimate."""
        out = Path(path)
        with open(out, "w", encoding="utf-8") as f:
            f.write("sequence,source,target,rte_m,rre_deg,ms,success,confidence,accepted,"
                    + ",".join(f"T{i}{j}" for i in range(3) for j in range(4)) + "\n")
            for r in self.records:
                T = ",".join(repr(float(x)) for x in r.transform[:3].ravel())
                f.write(f"{r.sequence},{r.source_index},{r.target_index},{r.rte!r},{r.rre!r},{r.seconds * 1e3!r},"
                        f"{int(r.success)},{r.confidence!r},{int(r.accepted)},{T}\n")
        return out


def _ms(result: EvaluationResult, seq: str) -> float:
    s = [r.seconds for r in result.records if r.sequence == seq]
    return float(np.mean(s) * 1e3) if s else float("nan")


# ------------------------------------------------------------------------------ harness
class _ScanCache:
    """The last few scans read (frame-gap pairs read every scan twice)."""

    def __init__(self, size: int = 24) -> None:
        self.size = size
        self._d: collections.OrderedDict = collections.OrderedDict()

    def get(self, label: str, dataset: Any, index: int) -> np.ndarray:
        key = (label, index)
        if key in self._d:
            self._d.move_to_end(key)
            return self._d[key]
        n = len(dataset)
        if not 0 <= index < n:
            raise DataError(f"sequence {label}: a pair uses frame {index}, but the sequence has {n} scans (0 .. {n - 1})")
        try:
            pts = dataset[index].points
        except (OSError, ValueError) as exc:  # a missing, truncated or malformed point file
            raise DataError(str(exc)) from exc
        if len(pts) == 0:
            raise DataError(f"{dataset.paths[index]}: the scan has no points")
        self._d[key] = pts
        if len(self._d) > self.size:
            self._d.popitem(last=False)
        return pts


def _describe(protocol: Any) -> str:
    if isinstance(protocol, PairProtocol):
        return repr(protocol)
    return f"{len(protocol)} listed pairs"


def _plan(data: Any, protocol: PairProtocol | Sequence[Pair], sequences: Sequence[Any] | None):
    """(label, dataset, pair) for every pair to evaluate."""
    if isinstance(data, Mapping):
        datasets = {sequence_label(k): v for k, v in data.items()}
        named = True
    else:
        names = tuple(getattr(data, "segment_names", ("0",)))
        datasets = {sequence_label(names[0]) if len(names) == 1 else "": data}
        named = False
    wanted = None if sequences is None else {sequence_label(s) for s in sequences}
    tasks = []
    if isinstance(protocol, PairProtocol):
        for label, ds in datasets.items():
            multi = len(getattr(ds, "segment_names", ())) > 1
            for p in protocol(ds):
                # datasets of several segments (scenes, logs): one row per segment
                seg = str(p.metadata.get("segment"))
                lab = (f"{label}/{seg}" if named else seg) if multi else label
                if wanted is None or lab in wanted or label in wanted:
                    tasks.append((lab, ds, p))
        return tasks
    pairs = list(protocol)
    listed = {sequence_label(q.metadata["sequence"]) for q in pairs if q.metadata.get("sequence") is not None}
    only = next(iter(datasets)) if len(datasets) == 1 else None
    for p in pairs:
        seq = p.metadata.get("sequence")
        lab = sequence_label(seq) if seq is not None else (only or "")
        if wanted is not None and lab not in wanted:
            continue
        if lab in datasets:
            tasks.append((lab, datasets[lab], p))
        elif only is not None and (wanted is not None or len(listed) <= 1):
            # one sequence folder and a list of one sequence (or filtered to one): use it under the list's label
            tasks.append((lab, datasets[only], p))
        else:
            raise DataError(
                f"the pair list has pairs of sequence(s) {', '.join(sorted(listed))}, but only "
                f"{', '.join(datasets)} was opened: give the KITTI root (it holds sequences/) or choose one "
                "sequence of the list"
            )
    return tasks


def evaluate(
    data: Any,
    protocol: PairProtocol | Sequence[Pair] | str,
    method: Any,
    *,
    rte_threshold: float = 2.0,
    rre_threshold: float = 5.0,
    sequences: Sequence[Any] | None = None,
    limit: int | None = None,
    progress: bool = False,
    method_name: str | None = None,
    warmup: int = 1,
) -> EvaluationResult:
    """Register every pair with ``method`` and score it.

    Args:
        data: a sequence dataset (:mod:`lidarreg.data.datasets`), or ``{sequence label: dataset}``
            (labels as :func:`sequence_label`: ``"08"``), e.g. from :func:`open_kitti`.
        protocol: a protocol of :mod:`lidarreg.data.pairs`, a list of :class:`~lidarreg.data.pairs.Pair`
            (a published list: pairs are matched to datasets by their ``sequence``), or a
            :func:`parse_protocol` string.
        method: ``method(source, target, init=None) -> (4, 4)``, or a :func:`get_method` spec.
        rte_threshold: success needs RTE < this (m), 2.0.
        rre_threshold: success needs RRE < this (degrees), 5.0.
        sequences: only the pairs of these sequence labels.
        limit: only the first ``limit`` pairs.
        progress: a tqdm bar on stderr.
        method_name: the label in reports (default: the method's ``name``).
        warmup: untimed calls of the method on the first pair before the timed run (1: the
            first call of a network pays for kernel loading and allocator growth, which
            would otherwise land on one pair's time).

    Returns:
        :class:`EvaluationResult`.

    Raises:
        DataError: no pairs, a pair beyond a sequence's scans, an unreadable or empty scan.
        ValueError: bad thresholds or ``limit``.
    """
    from tqdm import tqdm

    for what, v in (("rte_threshold", rte_threshold), ("rre_threshold", rre_threshold)):
        if not (float(v) > 0 and math.isfinite(float(v))):
            raise ValueError(f"{what}: expected a positive threshold, got {v!r}")
    if isinstance(protocol, str):
        protocol = parse_protocol(protocol)
    if isinstance(method, str):
        method = get_method(method)
    name = method_name or _method_name(method)
    tasks = _plan(data, protocol, sequences)
    if limit is not None:
        if int(limit) < 1:
            raise ValueError(f"limit: expected >= 1, got {limit}")
        tasks = tasks[: int(limit)]
    if not tasks:
        raise DataError(f"no pairs to evaluate ({_describe(protocol)} on the given data)")
    cache = _ScanCache()
    records: list[PairRecord] = []
    if int(warmup) > 0:
        label, ds, pair = tasks[0]
        src, tgt = cache.get(label, ds, pair.source_index), cache.get(label, ds, pair.target_index)
        for _ in range(int(warmup)):
            method(src, tgt, None)
    own = callable(getattr(method, "estimate", None))
    bar = tqdm(tasks, desc=f"eval {name}", unit="pair", disable=not progress)
    for label, ds, pair in bar:
        src = cache.get(label, ds, pair.source_index)
        tgt = cache.get(label, ds, pair.target_index)
        t0 = time.perf_counter()
        e = method.estimate(src, tgt, None) if own else None  # a network's confidence comes with its pose
        T = e.transform if own else method(src, tgt, None)
        dt = time.perf_counter() - t0
        T = np.asarray(T, dtype=np.float64)
        if T.shape == (4, 4) and not own:  # the confidence of a plain method's pose, untimed
            e = score_pose(src, tgt, T)
        if T.shape != (4, 4):
            raise RuntimeError(f"{name} returned a transform of shape {T.shape}, expected (4, 4)")
        e_t, e_r = registration_errors(T, pair.T_source_to_target)
        ok = bool(e_t[0] < rte_threshold and e_r[0] < rre_threshold)
        records.append(PairRecord(label, pair.source_index, pair.target_index, float(e_t[0]), float(e_r[0]), dt, ok, T,
                                  float(e.confidence), bool(e.accepted)))
        if progress:
            n_ok = sum(r.success for r in records)
            bar.set_postfix(RR=f"{100 * n_ok / len(records):.1f}%", ms=f"{dt * 1e3:.0f}")
    e_t = np.array([r.rte for r in records])
    e_r = np.array([r.rre for r in records])
    secs = np.array([r.seconds for r in records])
    return EvaluationResult(
        method=name,
        protocol=_describe(protocol),
        records=records,
        summary=summarize(e_t, e_r, rte_threshold=rte_threshold, rre_threshold=rre_threshold),
        per_sequence=per_sequence_summaries([r.sequence for r in records], e_t, e_r,
                                            rte_threshold=rte_threshold, rre_threshold=rre_threshold),
        ms_per_pair=float(secs.mean() * 1e3),
        seconds_total=float(secs.sum()),
    )


def evaluate_methods(
    data: Any, protocol: PairProtocol | Sequence[Pair] | str, methods: Iterable[Any], **kwargs: Any
) -> list[EvaluationResult]:
    """:func:`evaluate` for several methods on the same pairs (same reading, timing and scoring)."""
    if isinstance(protocol, str):
        protocol = parse_protocol(protocol)
    if not isinstance(protocol, PairProtocol):
        protocol = list(protocol)
    return [evaluate(data, protocol, m, **kwargs) for m in methods]

