"""Forward and backward time and memory of every stage of a RegFormer network on the CPU.

Runs a RegFormer network (default ``regformer_pp_kitti``) on a batch of scan pairs and prints a
markdown table with one row per stage, in the order of ``RegFormer.network``: the projection
of both clouds, the patch embedding, every Point Swin stage and patch merge of the backbone,
the association (BAT), FeatureOT, the pose head, the BEV coarse search (models that have
one), refiner levels 2, 1 and 0, the loss, and what runs between them ("glue": the
concatenations and splits, the pose conversions). ``--detail`` adds the parts of BAT (self-
and cross-attention blocks, all-to-all gathering) and of every refiner level (cost volume,
set upconvs, embedding MLP, pose head; "rest": the warp and the re-projection).

Columns (medians over ``--repeats`` runs of each kind, after one warm-up run):

* ``inference``: eval mode under ``torch.no_grad`` (what registering a batch costs);
* ``train fwd``: train mode, autograd recording (the loss included);
* ``train bwd``: the backward of the autograd nodes each stage created, from a
  ``torch.profiler`` run; ``param grads`` is the accumulation into the parameters' ``.grad``;
* ``fwd peak`` / ``kept``: c10 CPU allocator bytes (not RSS) from the same profiler run
  (``profile_memory=True``): the peak above what was live when the stage began, and what the
  stage still holds when it ends (in train mode: the activations saved for the backward).

How it measures: forward pre/post hooks on the model's submodules stamp ``time.perf_counter()``
at the start and end of every stage (a refiner level runs from the end of the previous
level's pose head to the end of its own); the model's code and numerics are untouched. In the
profiled run the same hooks open a ``record_function`` range per stage, and every backward
node (``autograd::engine::evaluate_function: ...``) is charged to the stage whose forward op
created it (matched by autograd sequence number). Profiler times carry the profiler's per-op
overhead; the notes give their sum beside the unprofiled backward. The process's peak
resident set (``resource.getrusage``) and its rise over the runs close the report.

Input: ``--batch`` pairs of one simulated drive (``lidarreg.data.sim``, the model's sensor, 5 frames
apart), or one pair of scan files (KITTI ``.bin`` or any :func:`lidarreg.data.io.read_points`
format) repeated ``--batch`` times, with the identity as ground truth (the loss value does
not change the timings).

Usage::

    python benchmarks/profile_layers.py [--model regformer_pp_kitti] [--batch 4] [--threads 2]
        [--repeats 5] [--half | --rows 64 --cols 1792] [--pair A.bin B.bin] [--detail] [--markdown]

``--half`` is a 32 x 896 image (half the HDL-64 grid each way, elevation rows); ``--rows`` /
``--cols`` any other size. ``--markdown`` prints the settings as a caption and the notes as a
list, for pasting into docs. Progress goes to stderr. Run with ``OMP_NUM_THREADS`` matching
``--threads`` on a shared machine.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the lidarreg commands (docs/training.md)

import argparse  # noqa: E402
import bisect  # noqa: E402
import dataclasses  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Callable, Sequence  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import Tensor, nn  # noqa: E402
from torch.autograd import DeviceType  # noqa: E402
from torch.profiler import ProfilerActivity, profile, record_function  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import lidarreg  # noqa: E402
import recipes  # noqa: E402
from lidarreg.runtime import keep_freed_memory  # noqa: E402


#: prefixes of the profiler ranges of the stages, of their parts (``--detail``) and of the
#: whole forward / backward
STAGE = "stage/"
PART = "part/"
WHOLE = "profile_layers/"
GLUE = "glue (between stages)"
PARAM_GRADS = "param grads"
BACKWARD_NODE = "autograd::engine::evaluate_function: "
HALF = (32, 896)


# ---------------------------------------------------------------------------- stage clock
class StageClock:
    """Start / end stamps of named stages, set from module hooks.

    ``times`` sums the seconds of every stage over one run (the projection runs twice). With
    ``profiling`` set, every stage is also a ``record_function`` range named ``stage/<name>``
    (a part of a stage, ``"<stage>: <part>"``, ``part/<stage>: <part>``).
    """

    def __init__(self) -> None:
        self.times: dict[str, float] = defaultdict(float)
        self.profiling = False
        self._open: dict[str, tuple[float, record_function | None]] = {}

    def reset(self) -> None:
        self.times = defaultdict(float)
        self._open.clear()

    def start(self, name: str) -> None:
        rf = None
        if self.profiling:
            rf = record_function((PART if ": " in name else STAGE) + name)
            rf.__enter__()
        self._open[name] = (time.perf_counter(), rf)

    def end(self, name: str) -> None:
        if name not in self._open:
            return
        t0, rf = self._open.pop(name)
        self.times[name] += time.perf_counter() - t0
        if rf is not None:
            rf.__exit__(None, None, None)


def install_hooks(model: nn.Module, clock: StageClock,
                  detail: bool = False) -> tuple[list[str], dict[str, list[str]], list]:
    """Hooks that time every stage of a :class:`recipes.RegFormer`.

    Returns (stage names in network order, {stage: its detail names} (``detail``: BAT's
    blocks and gathering, each refiner level's parts), hook handles). Stages the model lacks
    are left out.
    """
    names: list[str] = []
    parts: dict[str, list[str]] = defaultdict(list)
    handles: list = []

    def span(module: nn.Module | None, name: str, parent: str | None = None) -> None:
        if module is None:
            return
        key = name if parent is None else f"{parent}: {name}"
        handles.append(module.register_forward_pre_hook(lambda m, args: clock.start(key)))
        handles.append(module.register_forward_hook(lambda m, args, out: clock.end(key)))
        if parent is None:
            names.append(name)
        elif key not in parts[parent]:
            parts[parent].append(key)

    span(model.projection, "projection (2 clouds)")
    bb = model.backbone
    if all(hasattr(bb, a) for a in ("embedding", "stages", "merges")):  # Point Swin
        span(bb.embedding, "patch embedding")
        for i, (stage, merge) in enumerate(zip(bb.stages, bb.merges)):
            depth = getattr(stage, "depth", None)
            span(stage, f"swin stage {i + 1} (level {i}" + (f", {depth} blocks)" if depth is not None else ")"))
            span(merge, f"patch merge {i} -> {i + 1}")
    else:
        span(bb, f"backbone ({type(bb).__name__})")
    assoc = model.association
    is_bat = type(assoc).__name__ == "BijectiveAssociation"
    assoc_name = f"association ({'BAT' if is_bat else type(assoc).__name__})"
    span(assoc, assoc_name)
    if detail and is_bat:
        for blk in assoc.self_blocks:
            span(blk, "self-attention blocks", assoc_name)
        for blk in assoc.cross_blocks or ():
            span(blk, "cross-attention blocks", assoc_name)
        span(assoc.gather, "all-to-all gathering", assoc_name)
    span(model.feature_ot, "FeatureOT")
    span(model.pose_head, f"pose head ({type(model.pose_head).__name__})")
    span(model.coarse_search, "coarse search (BEV)")
    ref = model.refiner
    levels = (2, 1, 0)
    handles.append(ref.register_forward_pre_hook(lambda m, args: clock.start("refiner level 2")))
    for j, lv in enumerate(levels):
        nxt = levels[j + 1] if j + 1 < len(levels) else None
        level = f"refiner level {lv}"

        def after_head(m, args, out, level=level, nxt=nxt):
            clock.end(level)
            if nxt is not None:
                clock.start(f"refiner level {nxt}")

        names.append(level)
        if detail:
            span(ref.cost[lv], "cost volume", level)
            span(ref.upconv[lv], "set upconv", level)
            span(ref.embed[lv], "embedding MLP", level)
            if ref.mask_upconv is not None:
                span(ref.mask_upconv[lv], "mask set upconv", level)
            span(ref.head[lv], "pose head", level)
        handles.append(ref.head[lv].register_forward_hook(after_head))  # after the detail hooks
    names.append("loss")
    return names, dict(parts), handles


# --------------------------------------------------------------------------------- inputs
def make_sensor(config: recipes.RegFormerConfig, rows: int | None, cols: int | None) -> lidarreg.Sensor | None:
    """The model's sensor resized to rows x cols (elevation rows), or None to keep it."""
    base = config.sensor_model
    h, w = rows or base.height, cols or base.width
    if (h, w) == (base.height, base.width):
        return None
    return dataclasses.replace(base, height=h, width=w, rows="elevation", name=f"{base.name}_{h}x{w}")


def simulated_batch(sensor: str, batch: int) -> tuple[list[Tensor], list[Tensor], Tensor, str]:
    """``batch`` pairs of one simulated drive, 5 frames apart, 20 frames between pairs."""
    from lidarreg.data.sim import SimulatedPairs

    data = SimulatedPairs(sensor, frame_gap=5, seed=0, length=batch, pairs_per_world=batch, stride=20)
    items = [data[i] for i in range(batch)]
    src, tgt, T = [it[0] for it in items], [it[1] for it in items], torch.stack([it[2] for it in items])
    return src, tgt, T, f"simulated {sensor} drive (seed 0), pairs 5 frames apart"


def file_batch(paths: Sequence[str], batch: int) -> tuple[list[Tensor], list[Tensor], Tensor, str]:
    """One pair of scan files repeated ``batch`` times; identity as the ground truth."""
    from lidarreg.data.io import read_points

    a, b = (torch.from_numpy(np.ascontiguousarray(read_points(p), dtype=np.float32)) for p in paths)
    T = torch.eye(4).expand(batch, 4, 4).clone()
    return [a] * batch, [b] * batch, T, f"{Path(paths[0]).name} -> {Path(paths[1]).name} (x{batch})"


# ---------------------------------------------------------------------- profiler parsing
def _stage_of(t: int, starts: list[int], ranges: list[tuple[int, int, str]]) -> str | None:
    """The range holding time ``t`` (ranges sorted, not overlapping), or None."""
    i = bisect.bisect_right(starts, t) - 1
    if i >= 0 and t < ranges[i][1]:
        return ranges[i][2]
    return None


def _backward(events, ranges: list[tuple[int, int, str]], bwd_start: int, outside: str | None) -> dict[str, float]:
    """Seconds of the backward nodes per range of the forward that created them.

    Forward ops map to the range they ran in (``outside`` where none); a backward node maps
    through its autograd sequence number (the op before it where no forward op has that
    number, as for custom autograd functions); parameter gradient accumulation is
    :data:`PARAM_GRADS`.
    """
    starts = [r[0] for r in ranges]
    seq_stage: dict[int, str | None] = {}
    for e in events:
        seq = e.sequence_nr()
        if seq < 0 or e.start_ns() >= bwd_start or e.name().startswith((STAGE, PART, WHOLE)):
            continue
        seq_stage.setdefault(seq, _stage_of(e.start_ns(), starts, ranges) or outside)
    seqs = sorted(seq_stage)
    bwd: dict[str, float] = defaultdict(float)
    for e in events:
        name = e.name()
        if not name.startswith(BACKWARD_NODE):
            continue
        seq = e.sequence_nr()
        if "AccumulateGrad" in name:
            stage = PARAM_GRADS if outside is not None else None
        elif seq in seq_stage:
            stage = seq_stage[seq]
        else:
            i = bisect.bisect_right(seqs, seq) - 1
            stage = seq_stage[seqs[i]] if seq >= 0 and i >= 0 else outside
        if stage is not None:
            bwd[stage] += e.duration_ns() * 1e-9
    return dict(bwd)


class _Allocations:
    """Live c10 CPU allocator bytes over time, from the profiler's ``[memory]`` events."""

    def __init__(self, events) -> None:
        mem = sorted((e.start_ns(), e.nbytes()) for e in events
                     if e.name() == "[memory]" and e.device_type() == DeviceType.CPU)
        self.t = [m[0] for m in mem]
        self.live = np.cumsum([m[1] for m in mem]) if mem else np.zeros(0)

    def peak_kept(self, t0: int, t1: int) -> tuple[float, float]:
        """(peak above the bytes live at ``t0``, bytes live at ``t1`` minus those at ``t0``)."""
        i0, i1 = bisect.bisect_left(self.t, t0), bisect.bisect_right(self.t, t1)
        base = float(self.live[i0 - 1]) if i0 > 0 else 0.0
        if i1 <= i0:
            return 0.0, 0.0
        return max(0.0, float(self.live[i0:i1].max()) - base), float(self.live[i1 - 1]) - base


def attribute(events) -> dict:
    """Backward seconds per stage (and part), and allocator bytes per forward stage, from kineto events.

    Returns ``{"bwd": {stage: s}, "bwd_sum": s, "peak": {stage: bytes}, "kept": {stage: bytes},
    "fwd_peak", "fwd_kept", "bwd_peak": bytes}``.
    """
    stages, parts, whole = [], [], {}
    for e in events:
        name, t0 = e.name(), e.start_ns()
        for prefix, into in ((STAGE, stages), (PART, parts)):
            if name.startswith(prefix):
                into.append((t0, t0 + e.duration_ns(), name[len(prefix):]))
        if name.startswith(WHOLE):
            whole[name[len(WHOLE):]] = (t0, t0 + e.duration_ns())
    stages.sort()
    parts.sort()
    bwd_start = whole["backward"][0]
    bwd = _backward(events, stages, bwd_start, GLUE)
    bwd_sum = sum(bwd.values())
    bwd.update(_backward(events, parts, bwd_start, None))
    mem = _Allocations(events)
    peak: dict[str, float] = defaultdict(float)
    kept: dict[str, float] = defaultdict(float)
    for t0, t1, name in stages + parts:
        p, k = mem.peak_kept(t0, t1)
        peak[name] = max(peak[name], p)
        kept[name] += k
    fwd_peak, fwd_kept = mem.peak_kept(*whole["forward"])
    bwd_peak, _ = mem.peak_kept(*whole["backward"])
    return {"bwd": bwd, "bwd_sum": bwd_sum, "peak": dict(peak), "kept": dict(kept),
            "fwd_peak": fwd_peak, "fwd_kept": fwd_kept, "bwd_peak": bwd_peak}


# ----------------------------------------------------------------------------- the runs
class Profiler:
    """The three kinds of run on one model and batch, each returning per-stage seconds."""

    def __init__(self, model: nn.Module, source, target, T: Tensor, detail: bool = False) -> None:
        self.model, self.source, self.target, self.T = model, source, target, T
        self.clock = StageClock()
        self.names, self.parts, self.handles = install_hooks(model, self.clock, detail)

    def _loss(self, out) -> Tensor:
        self.clock.start("loss")
        loss = self.model.loss(out, self.T).total
        self.clock.end("loss")
        return loss

    def inference(self) -> dict[str, float]:
        """One eval-mode forward under no_grad: stage seconds and ``total``."""
        self.model.eval()
        self.clock.reset()
        with torch.no_grad():
            t0 = time.perf_counter()
            self.model(self.source, self.target)
            total = time.perf_counter() - t0
        return {**self.clock.times, "total": total}

    def train(self) -> tuple[dict[str, float], float]:
        """One train-mode forward (loss included) and backward: (stage seconds and ``total``, backward seconds)."""
        self.model.train()
        self.model.zero_grad(set_to_none=True)
        self.clock.reset()
        torch.manual_seed(0)  # the same stochastic depth every run
        t0 = time.perf_counter()
        loss = self._loss(self.model(self.source, self.target))
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        return {**self.clock.times, "total": t1 - t0}, t2 - t1

    def profiled_train(self) -> dict:
        """One train step under torch.profiler (allocations recorded): :func:`attribute` of it."""
        self.model.train()
        self.model.zero_grad(set_to_none=True)
        self.clock.reset()
        torch.manual_seed(0)
        self.clock.profiling = True
        try:
            with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
                with record_function(WHOLE + "forward"):
                    loss = self._loss(self.model(self.source, self.target))
                with record_function(WHOLE + "backward"):
                    loss.backward()
        finally:
            self.clock.profiling = False
        return attribute(prof.profiler.kineto_results.events())


def _median(values: list[float]) -> float | None:
    return statistics.median(values) if values else None


def _rest(parent: str) -> str:
    return f"{parent}: rest"


def _fill_rest(times: dict[str, float], names: list[str], parts: dict[str, list[str]], total: float | None) -> None:
    """Add what no stage covers (:data:`GLUE`, given the total) and what no part of a stage covers."""
    if total is not None:
        times[GLUE] = total - sum(times.get(n, 0.0) for n in names)
    for parent, keys in parts.items():
        if parent in times:
            times[_rest(parent)] = times[parent] - sum(times.get(k, 0.0) for k in keys)


def run(prof: Profiler, repeats: int, progress: Callable[[str], None]) -> tuple[list[dict], dict]:
    """Warm-up, then ``repeats`` runs of each kind; the table rows (ms, MiB) and the totals."""
    progress("warm-up")
    prof.inference()
    prof.train()
    inf, trn, bwd_total, attr = [], [], [], []
    for r in range(repeats):
        progress(f"repeat {r + 1}/{repeats}")
        inf.append(prof.inference())
        t, b = prof.train()
        trn.append(t)
        bwd_total.append(b)
        attr.append(prof.profiled_train())
    names, parts = prof.names, prof.parts
    for d in inf + trn:
        _fill_rest(d, names + ["loss"], parts, d["total"])
    for a in attr:
        _fill_rest(a["bwd"], names, parts, None)
    ms, mib = 1e3, 1 / 2**20
    order = []
    for name in [*names, GLUE, PARAM_GRADS]:
        order.append((name, False))
        if name in parts:
            order += [(k, True) for k in parts[name]] + [(_rest(name), True)]
    rows = []
    for name, is_part in order:
        row = {"stage": ("  ↳ " + name.split(": ", 1)[1]) if is_part else name, "part": is_part,
               "inference": None if name == "loss" else _median([d[name] * ms for d in inf if name in d]),
               "train_fwd": None if name == PARAM_GRADS else _median([d[name] * ms for d in trn if name in d]),
               "train_bwd": _median([a["bwd"][name] * ms for a in attr if name in a["bwd"]]),
               "peak": _median([a["peak"][name] * mib for a in attr if name in a["peak"]]),
               "kept": _median([a["kept"][name] * mib for a in attr if name in a["kept"]])}
        if all(row[k] is None for k in ("inference", "train_fwd", "train_bwd")):
            continue
        row["step"] = (row["train_fwd"] or 0.0) + (row["train_bwd"] or 0.0)
        rows.append(row)
    step = sum(r["step"] for r in rows if not r["part"])
    for r in rows:
        r["share"] = 100 * r["step"] / step if step else None
    totals = {
        "inference": _median([d["total"] * ms for d in inf]),
        "train_fwd": _median([d["total"] * ms for d in trn]),
        "train_bwd": _median([b * ms for b in bwd_total]),
        "train_bwd_profiled": _median([a["bwd_sum"] * ms for a in attr]),
        "fwd_peak": _median([a["fwd_peak"] * mib for a in attr]),
        "fwd_kept": _median([a["fwd_kept"] * mib for a in attr]),
        "bwd_peak": _median([a["bwd_peak"] * mib for a in attr]),
    }
    return rows, totals


# ------------------------------------------------------------------------------- memory
def _rss_mib(field: str) -> float | None:
    """``VmRSS`` / ``VmHWM`` of this process in MiB (Linux), else None."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def max_rss_mib() -> float:
    """Peak resident set of this process so far (``resource.getrusage``), MiB."""
    import resource

    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kib / 1024 if sys.platform != "darwin" else kib / 2**20  # macOS reports bytes


# ------------------------------------------------------------------------------- output
COLUMNS = [("stage", "stage", "s"), ("inference", "inference ms", ".1f"), ("train_fwd", "train fwd ms", ".1f"),
           ("train_bwd", "train bwd ms", ".1f"), ("step", "fwd+bwd ms", ".1f"), ("share", "% of step", ".1f"),
           ("peak", "fwd peak MiB", ".1f"), ("kept", "kept MiB", ".1f")]


def markdown_table(rows: list[dict], totals: dict) -> str:
    """An aligned markdown table: the stage rows (parts indented), then the measured totals."""
    total_row = {"stage": "**total** (measured, unprofiled)", "inference": totals["inference"],
                 "train_fwd": totals["train_fwd"], "train_bwd": totals["train_bwd"],
                 "step": (totals["train_fwd"] or 0.0) + (totals["train_bwd"] or 0.0), "share": None,
                 "peak": totals["fwd_peak"], "kept": totals["fwd_kept"]}
    cells = [[h for _, h, _ in COLUMNS]]
    for r in [*rows, total_row]:
        cells.append([("-" if r.get(k) is None else format(r[k], f)) for k, _, f in COLUMNS])
    widths = [max(len(c[i]) for c in cells) for i in range(len(COLUMNS))]
    lines = []
    for j, c in enumerate(cells):
        lines.append("| " + " | ".join(v.ljust(w) if i == 0 else v.rjust(w)
                                       for i, (v, w) in enumerate(zip(c, widths))) + " |")
        if j == 0:
            lines.append("|" + "|".join(("-" * (w + 1) + ":") if i else ("-" * (w + 2))
                                        for i, w in enumerate(widths)) + "|")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="regformer_pp_kitti", help="a registered recipe (recipes.list_models())")
    ap.add_argument("--batch", type=int, default=4, help="pairs per batch")
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs of each kind (medians reported)")
    size = ap.add_mutually_exclusive_group()
    size.add_argument("--half", action="store_true", help=f"a {HALF[0]} x {HALF[1]} image (elevation rows)")
    size.add_argument("--rows", type=int, default=None, help="image rows (default: the model's sensor)")
    ap.add_argument("--cols", type=int, default=None, help="image columns (default: the model's sensor)")
    ap.add_argument("--pair", nargs=2, metavar=("SOURCE", "TARGET"), default=None,
                    help="two scan files (KITTI .bin or any lidarreg.data.io format) instead of simulated scans")
    ap.add_argument("--detail", action="store_true",
                    help="also split BAT (blocks, gathering) and every refiner level (cost volume, upconvs, MLP, head)")
    ap.add_argument("--markdown", action="store_true", help="caption and notes as markdown, for docs")
    ap.add_argument("--plain", action="store_true",
                    help="do not keep freed memory (lidarreg.runtime.keep_freed_memory, as the trainer does)")
    args = ap.parse_args()
    if args.batch < 1 or args.repeats < 1 or args.threads < 1:
        ap.error("--batch, --repeats and --threads must be >= 1")
    if args.half and args.cols is not None:
        ap.error("--half fixes the image size; leave out --cols")
    torch.set_num_threads(args.threads)
    kept = False if args.plain else keep_freed_memory()

    def progress(msg: str) -> None:
        print(f"[profile_layers] {msg}", file=sys.stderr, flush=True)

    config = recipes.get_config(args.model)
    rows, cols = (HALF if args.half else (args.rows, args.cols))
    sensor = make_sensor(config, rows, cols)
    torch.manual_seed(0)
    model = recipes.create_model(args.model, **({"sensor": sensor} if sensor is not None else {}))
    s = sensor or config.sensor_model
    progress(f"{args.model}: {model.num_parameters():,} parameters, {s.height} x {s.width} ({s.rows} rows)")
    if args.pair:
        src, tgt, T, label = file_batch(args.pair, args.batch)
    else:
        progress("simulating the scans")
        src, tgt, T, label = simulated_batch(config.sensor_model.name, args.batch)

    rss_before = _rss_mib("VmRSS")
    prof = Profiler(model, src, tgt, T, detail=args.detail)
    table, totals = run(prof, args.repeats, progress)
    rss_peak = max_rss_mib()

    setup = (f"{args.model}, {s.height} x {s.width} image ({s.rows} rows), batch {args.batch}, "
             f"{label}; {args.threads} thread{'s' if args.threads > 1 else ''}, torch {torch.__version__}, "
             f"{platform.machine()} CPU; medians of {args.repeats}"
             + ("; malloc keeps freed memory (as the trainer)" if kept else "; malloc unchanged (--plain)"))
    rss = (f"peak resident set {rss_peak:.0f} MiB (resource.getrusage), "
           + (f"{rss_peak - rss_before:.0f} MiB above the resident set before the first run"
              if rss_before is not None else "no resident set before the runs to compare (not Linux)"))
    notes = [
        "inference: eval mode under no_grad; train fwd: train mode with autograd (loss included); "
        "times from forward pre/post hooks (time.perf_counter).",
        "train bwd: backward nodes charged to the stage whose forward created them, from a torch.profiler "
        f"run; their profiled sum is {totals['train_bwd_profiled']:.1f} ms against {totals['train_bwd']:.1f} ms "
        "unprofiled (the difference: the profiler's overhead and the engine's work between nodes).",
        "fwd peak / kept: c10 CPU allocator bytes recorded by torch.profiler (profile_memory=True), not RSS: the "
        "peak above the bytes live at the stage's start, and what the stage still holds at its end (in train "
        f"mode: activations saved for the backward). Whole train forward: peak {totals['fwd_peak']:.0f} MiB, "
        f"kept {totals['fwd_kept']:.0f} MiB; backward: peak {totals['bwd_peak']:.0f} MiB above its start.",
        f"Process: {rss}.",
    ]
    if any(r["part"] for r in table):
        notes.append("↳ rows: parts of the stage above them (% of step: of the whole step); rest = the stage "
                     "minus its parts; a part that runs several times (the BAT blocks): times and kept summed, "
                     "fwd peak of one call.")
    bullet = "*" if args.markdown else "-"
    print(f"*{setup}.*\n" if args.markdown else f"{setup}\n")
    print(markdown_table(table, totals))
    print()
    for n in notes:
        print(f"{bullet} {n}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
