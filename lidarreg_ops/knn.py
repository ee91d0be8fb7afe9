"""``knn_points`` and ``radius_search``: dense all-pairs neighbour search.

For unstructured point sets (no range image): every query is compared with
every reference point of its batch element. Backends:

* ``"reference"``: chunked plain PyTorch brute force (any device), the oracle
  (:mod:`lidarreg_ops.reference.knn`).
* ``"cpu"``: :class:`scipy.spatial.cKDTree` (CPU tensors only).
* ``"cuda"``: KeOps ``Kmin_argKmin`` on the GPU (CUDA tensors only).
* ``"keops"``: KeOps on whatever device the inputs are on (CPU included; slow
  there, meant for testing the KeOps path without a GPU).
* ``None``: ``"cpu"`` for CPU tensors, ``"cuda"`` for CUDA tensors when KeOps
  imports and runs there, else ``"reference"``.

Every backend returns bit-identical indices. The ordering contract: neighbours
are sorted by ascending squared distance, ties broken by the lower reference
index, where the squared distance is :func:`~lidarreg_ops.reference.knn.sqdist_exact`
(float64, ``(dx*dx + dy*dy) + dz*dz``, each op rounded). The tree and KeOps
backends fetch a few extra candidates with their own (approximate) distances,
recompute the exact ones, and keep a row only if it is provably exact, i.e.
the k-th exact distance (or the radius) is below the last fetched candidate's
distance by more than the backend's rounding error; other rows are fetched again
with more candidates (tree) or recomputed by brute force.

KeOps is imported lazily; it compiles each formula with the host compiler on
first use (a few seconds) into ``$LIDARREG_KEOPS_CACHE`` (default
``~/.cache/lidarreg/keops``).
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
from typing import Optional, Sequence

import torch

from ._backend import BackendUnavailableError, resolve_backend
from ._validate import check_same_device
from .reference import knn as _ref

__all__ = ["knn_points", "radius_search", "KNN_BACKENDS", "keops_cache_dir"]

#: Backend names accepted by :func:`knn_points` and :func:`radius_search`.
KNN_BACKENDS = ("reference", "cpu", "cuda", "keops")

_FLOATS = (torch.float32, torch.float64)

# Coordinates above this magnitude may overflow float64 squared distances in
# the tree / KeOps arithmetic; such inputs are searched with the reference.
_HUGE = 1e150
# float32 KeOps arithmetic overflows above ~1.8e19; compute in float64 beyond this.
_F32_SAFE = 1e18
# Relative error bounds (generous) of the backends' own squared distances.
_REL_ERR_TREE = 1e-9
_REL_ERR_KEOPS = {torch.float32: 1e-5, torch.float64: 1e-9}
# cKDTree queries run on blocks of rows with at most this many (row, candidate) entries.
_TREE_BLOCK_ENTRIES = 2**19


# ----------------------------------------------------------------------------
# input validation
# ----------------------------------------------------------------------------


def _check_points(name: str, t: object, letter: str) -> torch.Tensor:
    shape = f"({letter}, 3) or (B, {letter}, 3)"
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape {shape}, got {type(t).__name__}")
    if t.dim() not in (2, 3) or t.shape[-1] != 3:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
    if t.dtype not in _FLOATS:
        raise TypeError(f"{name} must have dtype float32 or float64, got {str(t.dtype).replace('torch.', '')}")
    return t


def _check_lengths(name: str, lengths: object, B: int, limit: int, batched: bool) -> list[int] | None:
    if lengths is None:
        return None
    if not batched:
        raise ValueError(f"{name} needs batched inputs of shape (B, *, 3)")
    if isinstance(lengths, torch.Tensor):
        if lengths.dtype.is_floating_point or lengths.dtype.is_complex or lengths.dtype == torch.bool:
            raise TypeError(f"{name} must be an int64 tensor of shape (B,), got dtype {lengths.dtype}")
        if lengths.dim() != 1 or lengths.shape[0] != B:
            raise ValueError(f"{name} must have shape ({B},), got {tuple(lengths.shape)}")
        vals = [int(v) for v in lengths.tolist()]
    else:
        try:
            vals = [int(v) for v in lengths]  # type: ignore[union-attr]
        except TypeError:
            raise TypeError(f"{name} must be an int64 tensor of shape (B,), got {type(lengths).__name__}") from None
        if len(vals) != B:
            raise ValueError(f"{name} must have shape ({B},), got length {len(vals)}")
    for v in vals:
        if v < 0 or v > limit:
            raise ValueError(f"{name} values must be in [0, {limit}], got {v}")
    return vals


def _check_count(name: str, v: object) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        try:
            import numpy as np

            ok = isinstance(v, np.integer)
        except ImportError:  # pragma: no cover
            ok = False
        if not ok:
            raise TypeError(f"{name} must be an int, got {type(v).__name__}")
    v = int(v)
    if v < 1:
        raise ValueError(f"{name} must be >= 1, got {v}")
    return v


def _prepare(query, ref, ref_lengths, query_lengths):
    _check_points("query", query, "N")
    _check_points("ref", ref, "M")
    if query.dim() != ref.dim():
        raise ValueError(
            f"query and ref must both be unbatched (N, 3)/(M, 3) or both batched (B, N, 3)/(B, M, 3), "
            f"got {tuple(query.shape)} and {tuple(ref.shape)}"
        )
    if query.dtype != ref.dtype:
        raise TypeError(f"query and ref must have the same dtype, got {query.dtype} and {ref.dtype}")
    device = check_same_device(query=query, ref=ref)
    batched = query.dim() == 3
    q3 = query if batched else query.unsqueeze(0)
    r3 = ref if batched else ref.unsqueeze(0)
    if q3.shape[0] != r3.shape[0]:
        raise ValueError(f"batch size mismatch: query has B={q3.shape[0]} but ref has B={r3.shape[0]}")
    for name, lengths in (("ref_lengths", ref_lengths), ("query_lengths", query_lengths)):
        if isinstance(lengths, torch.Tensor) and lengths.device != device and lengths.device.type != "cpu":
            raise ValueError(f"{name} must be on {device} or the CPU, got {lengths.device}")
    rl = _check_lengths("ref_lengths", ref_lengths, r3.shape[0], r3.shape[1], batched)
    ql = _check_lengths("query_lengths", query_lengths, q3.shape[0], q3.shape[1], batched)
    return q3, r3, rl, ql, batched, device


# ----------------------------------------------------------------------------
# backend availability
# ----------------------------------------------------------------------------

_lock = threading.Lock()
_keops_mod: dict[str, object] = {}
_keops_import_error: list[str] = []
_status: dict[str, str | None] = {}


def keops_cache_dir() -> str:
    """Folder KeOps compiles into: ``$LIDARREG_KEOPS_CACHE`` or ``~/.cache/lidarreg/keops``."""
    path = os.environ.get("LIDARREG_KEOPS_CACHE")
    if not path:
        path = os.path.join(os.path.expanduser("~"), ".cache", "lidarreg", "keops")
    return path


@contextlib.contextmanager
def _temp_env(**values: str):
    old = {k: os.environ.get(k) for k in values}
    for k, v in values.items():
        if old[k] is None:
            os.environ[k] = v
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)


def _import_keops():
    """Import pykeops once (quietly), point its build folder at our cache; return LazyTensor."""
    with _lock:
        if "LazyTensor" in _keops_mod:
            return _keops_mod["LazyTensor"]
        if _keops_import_error:
            raise ImportError(_keops_import_error[0])
        cache = keops_cache_dir()
        try:
            os.makedirs(cache, exist_ok=True)
            # keopscore reads these at import; only defaults, the user's settings win.
            with _temp_env(PYKEOPS_VERBOSE="0", KEOPS_VERBOSE="0", KEOPS_CACHE_FOLDER=cache):
                import pykeops
                from pykeops.torch import LazyTensor
            try:
                sub = pykeops.config.pykeops_base.get_default_build_folder_name()
            except Exception:  # pragma: no cover - older pykeops
                sub = "build"
            build = os.path.join(cache, sub)
            if os.path.realpath(str(pykeops.get_build_folder())) != os.path.realpath(build):
                pykeops.set_build_folder(build)
        except Exception as exc:  # ImportError, OSError, compiler set-up errors...
            _keops_import_error.append(f"pykeops could not be imported: {type(exc).__name__}: {exc}")
            raise ImportError(_keops_import_error[0]) from exc
        _keops_mod["LazyTensor"] = LazyTensor
        return LazyTensor


def _available(name: str) -> str | None:
    if name == "reference":
        return None
    with _lock:
        if name in _status:
            return _status[name]
    reason: str | None
    if name == "cpu":
        try:
            from scipy.spatial import cKDTree  # noqa: F401

            reason = None
        except Exception as exc:
            reason = f"scipy.spatial.cKDTree could not be imported: {exc}"
    elif name in ("cuda", "keops"):
        reason = None
        if name == "cuda" and not torch.cuda.is_available():
            reason = "torch.cuda.is_available() is False"
        if reason is None:
            try:
                _import_keops()
            except ImportError as exc:
                reason = str(exc)
        if reason is None and name == "cuda":
            # a tiny end-to-end run: KeOps may import but fail to compile for the GPU
            try:
                q = torch.rand(1, 5, 3, device="cuda")
                got = _keops_candidates(q, q, torch.ones(1, 5, dtype=torch.bool, device="cuda"), 1)[1]
                if got.shape != (1, 5, 16) or not bool((got[..., 0] == torch.arange(5, device="cuda")).all()):
                    reason = "KeOps returned wrong results in a self-test on the GPU"
            except Exception as exc:
                reason = f"KeOps failed on the GPU: {type(exc).__name__}: {exc}"
    else:  # pragma: no cover - resolve_backend filters names
        reason = f"unknown backend {name!r}"
    with _lock:
        _status[name] = reason
    return reason


# ----------------------------------------------------------------------------
# backends: each returns (B, N, k) int64 indices, -1 padded
# ----------------------------------------------------------------------------


def _margin(k: int) -> int:
    return max(2, k // 4)


def _safe_rows(kth: torch.Tensor, fetched_last: torch.Tensor, r2: float, rel: float) -> torch.Tensor:
    """Rows whose fetched candidates provably contain the exact answer.

    Every point not fetched has a backend distance >= ``fetched_last`` hence an
    exact one >= ``fetched_last / (1 + rel)``; the row is exact when that is
    above ``min(kth, r2)`` (then no unfetched point can rank in the result).
    """
    thr = torch.clamp(kth, max=r2)
    return (thr * (1.0 + rel) < fetched_last) | torch.isinf(fetched_last)


def _ckdtree_single(q: torch.Tensor, r: torch.Tensor, k: int, r2: float, memory_budget: int | None) -> torch.Tensor:
    """cKDTree search for finite float64 CPU points; indices into ``r``."""
    import numpy as np
    from scipy.spatial import cKDTree

    n, m = q.shape[0], r.shape[0]
    out = torch.full((n, k), -1, dtype=torch.int64)
    if n == 0 or m == 0:
        return out
    tree = cKDTree(r.numpy(), leafsize=16, compact_nodes=False, balanced_tree=False)
    # a slightly larger bound, so that rounding in the tree never drops a point within the radius
    ub = math.inf if math.isinf(r2) else math.nextafter(math.sqrt(r2) * (1.0 + 1e-6), math.inf)
    q_np = q.numpy()
    pending = torch.arange(n)
    K = min(m, k + _margin(k))
    for _ in range(3):
        still = []
        block = max(1, _TREE_BLOCK_ENTRIES // K)  # bounds the (rows, K) temporaries
        for s in range(0, pending.numel(), block):
            rows = pending[s : s + block]
            dd, ii = tree.query(q_np[rows.numpy()], k=K, distance_upper_bound=ub, workers=-1)
            dd = torch.from_numpy(np.asarray(dd, dtype=np.float64).reshape(-1, K))
            ii = torch.from_numpy(np.asarray(ii, dtype=np.int64).reshape(-1, K))
            missing = ii >= m
            cand = torch.where(missing, torch.full_like(ii, -1), ii)
            idx, kth = _ref.finalize_candidates(q[rows], r, cand, k, r2)
            if K >= m:
                safe = torch.ones(len(rows), dtype=torch.bool)
            else:
                # a row with missing entries holds every point the tree sees below the
                # bound ``ub``; the points beyond it are beyond the radius
                safe = missing[:, -1] | _safe_rows(kth, dd[:, -1] ** 2, r2, _REL_ERR_TREE)
            out[rows[safe]] = idx[safe]
            still.append(rows[~safe])
        pending = torch.cat(still)
        if pending.numel() == 0:
            return out
        K = min(m, 4 * K)
    out[pending] = _ref.knn_dense(q[pending], r, k, r2=r2, memory_budget=memory_budget)
    return out


def _search_cpu(query, ref, k, r2, rl, ql, memory_budget):
    B, N, _ = query.shape
    out = torch.full((B, N, k), -1, dtype=torch.int64)
    qvalid, rvalid = _ref.valid_masks(query, ref, rl, ql)
    for b in range(B):
        qrows = qvalid[b].nonzero().squeeze(1)
        rcols = rvalid[b].nonzero().squeeze(1)
        if qrows.numel() == 0 or rcols.numel() == 0:
            continue
        q64 = query[b, qrows].to(torch.float64).contiguous()
        r64 = ref[b, rcols].to(torch.float64).contiguous()
        loc = _ckdtree_single(q64, r64, k, r2, memory_budget)
        out[b, qrows] = torch.where(loc >= 0, rcols[loc.clamp(min=0)], loc)
    return out


def _keops_fetch(k: int) -> int:
    # powers of two from 16: only a few KeOps formulas (one per size and dtype) are compiled
    want = k + _margin(k)
    return max(16, 1 << (want - 1).bit_length())


def _keops_candidates(query, ref, rvalid, k, compute_dtype=None):
    """KeOps Kmin_argKmin over (B, N, M); returns (vals, ind) of shape (B, N, K)."""
    LazyTensor = _import_keops()
    B, N, _ = query.shape
    M = ref.shape[1]
    cd = compute_dtype or query.dtype
    K = _keops_fetch(k)
    q = torch.nan_to_num(query, nan=0.0, posinf=0.0, neginf=0.0).to(cd).contiguous()
    r = torch.where(rvalid[..., None], ref, torch.zeros((), dtype=ref.dtype, device=ref.device)).to(cd)
    valid = rvalid
    if M < K:  # pad with penalised dummies so that K candidates always exist
        r = torch.cat([r, r.new_zeros(B, K - M, 3)], dim=1)
        valid = torch.cat([rvalid, rvalid.new_zeros(B, K - M)], dim=1)
    if N == 1:  # KeOps would treat a single query row as a parameter (another formula)
        q = torch.cat([q, q], dim=1)
    pen = torch.where(valid, torch.zeros((), dtype=cd, device=r.device), torch.full((), math.inf, dtype=cd, device=r.device))
    X = LazyTensor(q[:, :, None, :])
    Y = LazyTensor(r.contiguous()[:, None, :, :])
    P = LazyTensor(pen.contiguous()[:, None, :, None])
    D = ((X - Y) ** 2).sum(-1) + P
    vals, ind = D.Kmin_argKmin(K, dim=2)
    return vals[:, :N], ind[:, :N].long()


def _search_keops(query, ref, k, r2, rl, ql, memory_budget):
    B, N, _ = query.shape
    M = ref.shape[1]
    dev = query.device
    out = torch.full((B, N, k), -1, dtype=torch.int64, device=dev)
    qvalid, rvalid = _ref.valid_masks(query, ref, rl, ql)
    if not bool(qvalid.any()) or not bool(rvalid.any()):
        return out
    cd = query.dtype
    if cd == torch.float32:
        big = max(_maxabs(query, qvalid), _maxabs(ref, rvalid))
        if big > _F32_SAFE:
            cd = torch.float64
    vals, ind = _keops_candidates(query, ref, rvalid, k, cd)
    K = ind.shape[-1]
    rel = _REL_ERR_KEOPS[cd]
    for b in range(B):
        qrows = qvalid[b].nonzero().squeeze(1)
        if qrows.numel() == 0:
            continue
        r64 = ref[b].to(torch.float64)
        n_valid = int(rvalid[b].sum())
        bad = []
        block = max(1, _TREE_BLOCK_ENTRIES // K)
        for s in range(0, qrows.numel(), block):
            rows = qrows[s : s + block]
            cand = ind[b, rows]
            v = vals[b, rows]
            # slots KeOps never filled (value inf) hold arbitrary indices; padded
            # and non-finite references carry an inf penalty: drop both
            ok = torch.isfinite(v) & (cand >= 0) & (cand < M)
            ok &= rvalid[b][cand.clamp(min=0, max=M - 1)]
            cand = torch.where(ok, cand, torch.full_like(cand, -1))
            idx, kth = _ref.finalize_candidates(query[b, rows].to(torch.float64), r64, cand, k, r2)
            if K >= n_valid:  # every valid reference point was fetched
                safe = torch.ones_like(kth, dtype=torch.bool)
            else:
                safe = _safe_rows(kth, v[:, -1].to(torch.float64), r2, rel)
            out[b, rows[safe]] = idx[safe]
            bad.append(rows[~safe])
        bad = torch.cat(bad)
        if bad.numel():
            rcols = rvalid[b].nonzero().squeeze(1)
            loc = _ref.knn_dense(query[b, bad].to(torch.float64), r64[rcols], k, r2=r2, memory_budget=memory_budget)
            out[b, bad] = torch.where(loc >= 0, rcols[loc.clamp(min=0)], loc)
    return out


def _maxabs(x: torch.Tensor, valid: torch.Tensor) -> float:
    if not bool(valid.any()):
        return 0.0
    return float(x[valid].abs().max())


def _search_reference(query, ref, k, r2, rl, ql, memory_budget):
    return _ref.knn_search_reference(
        query, ref, k, r2=r2, ref_lengths=rl, query_lengths=ql, memory_budget=memory_budget
    )


_SEARCH = {
    "reference": _search_reference,
    "cpu": _search_cpu,
    "cuda": _search_keops,
    "keops": _search_keops,
}


# ----------------------------------------------------------------------------
# public ops
# ----------------------------------------------------------------------------


def _dist2(query: torch.Tensor, ref: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Exact (contract) squared distances of the chosen neighbours, differentiable, 0 at -1."""
    B, N, k = idx.shape
    if ref.shape[1] == 0 or idx.numel() == 0:
        return torch.zeros((B, N, k), dtype=query.dtype, device=query.device)
    needs_grad = torch.is_grad_enabled() and (query.requires_grad or ref.requires_grad)
    if not needs_grad:  # same arithmetic, in row blocks to bound the float64 temporaries
        out = torch.empty((B, N, k), dtype=query.dtype, device=query.device)
        block = max(1, _TREE_BLOCK_ENTRIES // k)
        with torch.no_grad():
            for s in range(0, N, block):
                out[:, s : s + block] = _dist2_block(query[:, s : s + block], ref, idx[:, s : s + block])
        return out
    return _dist2_block(query, ref, idx)


def _dist2_block(query: torch.Tensor, ref: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    B, N, k = idx.shape
    q64 = query.to(torch.float64)
    r64 = ref.to(torch.float64)
    zero = torch.zeros((), dtype=torch.float64, device=query.device)
    # zero out non-finite points first: keeps NaN out of the gradients
    q64 = torch.where(torch.isfinite(q64).all(-1, keepdim=True), q64, zero)
    r64 = torch.where(torch.isfinite(r64).all(-1, keepdim=True), r64, zero)
    valid = idx >= 0
    flat = idx.clamp(min=0).reshape(B, N * k, 1).expand(-1, -1, 3)
    g = torch.gather(r64, 1, flat).reshape(B, N, k, 3)
    d = _ref.sqdist_exact(q64[:, :, None, :], g)
    return torch.where(valid, d, zero).to(query.dtype)


#: searches of at most this many (query, reference) pairs run the reference (all pairs at once)
#: when no backend is named: for the coarse tokens of BAT (4 x 112 x 112 pairs) cKDTree's
#: set-up costs milliseconds, the brute force a fraction of one
SMALL_SEARCH = 1 << 18


def _run(op, query, ref, k, r2, ref_lengths, query_lengths, backend, memory_budget):
    q3, r3, rl, ql, batched, device = _prepare(query, ref, ref_lengths, query_lengths)
    name = resolve_backend(op, backend, device, _available, KNN_BACKENDS)
    if name == "keops" and device.type not in ("cpu", "cuda"):
        raise BackendUnavailableError(f"{op}: backend='keops' runs on cpu or cuda tensors, got {device}")
    B, N, _ = q3.shape
    M = r3.shape[1]
    if backend is None and name == "cpu" and B * N * M <= SMALL_SEARCH:
        name = "reference"  # the same neighbours; building trees costs more than comparing all pairs
    if B == 0 or N == 0 or M == 0:
        idx = torch.full((B, N, k), -1, dtype=torch.int64, device=device)
    else:
        with torch.no_grad():
            qd, rd = q3.detach(), r3.detach()
            if name != "reference":
                qvalid, rvalid = _ref.valid_masks(qd, rd, rl, ql)
                if max(_maxabs(qd, qvalid), _maxabs(rd, rvalid)) > _HUGE:
                    name = "reference"
            idx = _SEARCH[name](qd, rd, k, r2, rl, ql, memory_budget)
    dist2 = _dist2(q3, r3, idx)
    if not batched:
        idx, dist2 = idx[0], dist2[0]
    return idx, dist2


@torch.library.custom_op("lidarreg::knn_search", mutates_args=())
def _knn_search_op(
    query: torch.Tensor,
    ref: torch.Tensor,
    k: int,
    r2: float,
    ref_lengths: Optional[torch.Tensor],
    query_lengths: Optional[torch.Tensor],
    backend: Optional[str],
) -> torch.Tensor:
    """The search as one opaque op for traced code (``torch.compile`` / ``torch.export``).

    cKDTree and KeOps cannot be traced; inside a trace :func:`knn_points` calls this op,
    whose implementation is the eager search, and recomputes ``dist2`` with torch ops.
    """
    idx, _ = _run("knn_points", query, ref, k, r2, ref_lengths, query_lengths, backend, None)
    return idx


@_knn_search_op.register_fake
def _(query, ref, k, r2, ref_lengths, query_lengths, backend):
    return query.new_empty((*query.shape[:-1], k), dtype=torch.long)


def _traced(query, ref, k, r2, ref_lengths, query_lengths, backend):
    """knn under torch.compile / export: the opaque search op plus differentiable dist2."""
    def as_tensor(x):
        return None if x is None else torch.as_tensor(x, dtype=torch.long, device=query.device)

    idx = torch.ops.lidarreg.knn_search(query, ref, k, r2, as_tensor(ref_lengths), as_tensor(query_lengths), backend)
    if query.dim() == 2:
        return idx, _dist2_block(query[None], ref[None], idx[None])[0]
    return idx, _dist2_block(query, ref, idx)


def knn_points(
    query: torch.Tensor,
    ref: torch.Tensor,
    k: int,
    *,
    ref_lengths: torch.Tensor | Sequence[int] | None = None,
    query_lengths: torch.Tensor | Sequence[int] | None = None,
    backend: str | None = None,
    memory_budget: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The k nearest reference points of every query point.

    Args:
        query: (N, 3) or (B, N, 3) float32/float64 query points.
        ref: (M, 3) or (B, M, 3) reference points, same dtype, device and
            batch size as ``query`` (both batched or both not).
        k: neighbours per query, >= 1 (may exceed M: the rest is -1 padding).
        ref_lengths: (B,) int64 (batched inputs only): ``ref[b, ref_lengths[b]:]``
            is padding and never returned.
        query_lengths: (B,) int64 (batched inputs only): rows
            ``query[b, query_lengths[b]:]`` return all -1.
        backend: ``None`` (best available), ``"reference"``, ``"cpu"``
            (cKDTree, CPU tensors), ``"cuda"`` (KeOps, CUDA tensors) or
            ``"keops"`` (KeOps on the inputs' device).
        memory_budget: bytes for the reference's ``(chunk, M)`` temporaries
            (also used by the brute-force fallback of the other backends);
            default :data:`lidarreg_ops.reference.knn.REFERENCE_MEMORY_BUDGET`.

    Returns:
        idx: (..., N, k) int64 indices into ``ref`` (per batch element), -1
        where fewer than k valid reference points exist.
        dist2: (..., N, k) squared distances in the dtype of the inputs, 0
        where idx is -1. Differentiable w.r.t. ``query`` and ``ref`` (idx is not).

        Neighbours are sorted by ascending squared distance, ties broken by
        the lower index, identically on every backend. The squared distance
        is computed in float64 as ``(dx*dx + dy*dy) + dz*dz`` (then rounded to
        the input dtype for ``dist2``, which overflows to inf for float32
        coordinates beyond ~1e19 while ``idx`` stays exact).

        Non-finite points: a reference point with a NaN/inf coordinate is
        never returned; a query with one gets all -1. Squared distances that
        overflow float64 (coordinates beyond ~1e154) count as non-finite.

    Raises:
        TypeError: a non-tensor, an integer/half/bfloat16 dtype, mixed
            dtypes, a non-int ``k`` or non-integer lengths.
        ValueError: a wrong rank or last dimension (the message names the
            argument), batched vs unbatched mix, batch or device mismatch,
            ``k < 1``, lengths of a wrong shape or outside ``[0, N]``/``[0, M]``.
        BackendUnavailableError: a named backend that cannot run here.
    """
    k = _check_count("k", k)
    if torch.compiler.is_compiling():
        return _traced(query, ref, k, math.inf, ref_lengths, query_lengths, backend)
    return _run("knn_points", query, ref, k, math.inf, ref_lengths, query_lengths, backend, memory_budget)


def radius_search(
    query: torch.Tensor,
    ref: torch.Tensor,
    radius: float,
    max_neighbors: int,
    *,
    ref_lengths: torch.Tensor | Sequence[int] | None = None,
    query_lengths: torch.Tensor | Sequence[int] | None = None,
    backend: str | None = None,
    memory_budget: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The (at most ``max_neighbors``) nearest reference points within ``radius``.

    A reference point is a neighbour when its squared distance (float64,
    as in :func:`knn_points`) is strictly below ``radius**2`` (``radius``
    converted to a Python float and squared in float64). Results are the
    first ``max_neighbors`` of those, nearest first, ties by lower index:
    exactly :func:`knn_points` with ``k=max_neighbors`` with the entries at or
    beyond the radius replaced by -1 / 0.

    Args:
        query, ref, ref_lengths, query_lengths, backend, memory_budget: as in
            :func:`knn_points`.
        radius: > 0 (``inf`` allowed: then this is :func:`knn_points`).
        max_neighbors: >= 1, the number of output columns.

    Returns:
        idx: (..., N, max_neighbors) int64, -1 padded.
        dist2: (..., N, max_neighbors) squared distances, input dtype, 0 at -1.

    Raises:
        TypeError: as :func:`knn_points`, and for a non-real ``radius``.
        ValueError: as :func:`knn_points`, and for ``radius <= 0`` or NaN.
        BackendUnavailableError: as :func:`knn_points`.
    """
    max_neighbors = _check_count("max_neighbors", max_neighbors)
    if isinstance(radius, torch.Tensor):
        if radius.numel() != 1:
            raise TypeError(f"radius must be a real number, got a tensor of shape {tuple(radius.shape)}")
        radius = radius.item()
    if isinstance(radius, bool) or not isinstance(radius, (int, float)) and not hasattr(radius, "__float__"):
        raise TypeError(f"radius must be a real number, got {type(radius).__name__}")
    radius = float(radius)
    if not radius > 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    r2 = radius * radius
    if torch.compiler.is_compiling():
        return _traced(query, ref, max_neighbors, r2, ref_lengths, query_lengths, backend)
    return _run("radius_search", query, ref, max_neighbors, r2, ref_lengths, query_lengths, backend, memory_budget)
