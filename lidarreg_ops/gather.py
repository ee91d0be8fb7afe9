"""``gather_points``: gather per-point features by (possibly -1) indices.

Plain PyTorch indexing: one ``index_select`` on the flattened batch with a
padding row appended for -1, which autograd differentiates (the backward is an
``index_add``). No custom kernel: ``benchmarks/bench_ops.py`` measures it at the
speed of a plain copy of the output bytes, which bounds what any gather kernel
could do (``torch.gather`` with an expanded index was 2-3x slower).
"""

from __future__ import annotations

import torch

from ._validate import check_same_device, check_tensor

__all__ = ["gather_points"]


def gather_points(features: torch.Tensor, idx: torch.Tensor, *, fill: float = 0.0,
                  check_range: bool = True) -> torch.Tensor:
    """Gather rows of ``features`` per batch element.

    Args:
        features: (B, M, C) values to gather (any dtype; differentiable).
        idx: (B, *S) int64 row indices into ``features[b]``; -1 marks padding.
        fill: value written where idx is -1.
        check_range: check that every index is in ``[-1, M)`` (two reductions and a
            synchronisation); False for indices that are so by construction, such as those of
            the layers' own neighbour searches (an index >= M then raises in ``index_select``
            or reads the fill row).

    Returns:
        (B, *S, C): ``out[b, s] = features[b, idx[b, s]]``, ``fill`` where ``idx == -1``.

    Raises:
        ValueError: shape or batch mismatch, or an index outside ``[-1, M)``.
    """
    check_tensor("features", features, shape="(B, M, C)", ndim=3)
    check_tensor("idx", idx, shape="(B, *S)", dtypes=(torch.int64,))
    if idx.dim() < 1 or idx.shape[0] != features.shape[0]:
        raise ValueError(f"idx must have shape (B, *S) with B={features.shape[0]}, got {tuple(idx.shape)}")
    check_same_device(features=features, idx=idx)
    B, M, C = features.shape
    lead = idx.shape[1:]
    flat = idx.reshape(B, -1)
    if check_range and flat.numel() and not torch.compiler.is_compiling():  # eager-only check (data dependent)
        lo, hi = int(flat.min()), int(flat.max())
        if lo < -1 or hi >= M:
            raise ValueError(f"idx values must be in [-1, {M}), got min {lo}, max {hi}")
    # one extra row holds the fill value; -1 points at it
    table = torch.cat([features.reshape(B * M, C), features.new_full((1, C), fill)])
    valid = flat >= 0
    if B > 1:  # rows of the flattened batch (one batch element: the indices themselves)
        flat = flat + torch.arange(B, device=idx.device).unsqueeze(1) * M
    rows = torch.where(valid, flat, B * M)
    return table.index_select(0, rows.reshape(-1)).reshape(B, *lead, C)
