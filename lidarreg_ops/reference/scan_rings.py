"""Plain-PyTorch reference of :func:`lidarreg_ops.scan_rings`."""

from __future__ import annotations

import math

import torch

__all__ = ["scan_rings"]


def scan_rings(az: torch.Tensor, elev: torch.Tensor, max_jump: float, reach: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The rings of a scan stored laser by laser, by ``cumsum`` and ``cummax`` of the wrapped
    azimuth steps and an ``argmax`` of the elevation jumps around every boundary. See
    :func:`lidarreg_ops.scan_rings`."""
    step = torch.remainder(torch.diff(az) + math.pi, 2 * math.pi) - math.pi
    jumps = torch.count_nonzero(step.abs() > max_jump)
    # the sign of the (lower) median step, without a selection: s_m >= 0 for m = (n - 1) // 2
    # exactly when at most m steps are negative
    forward = int((step < 0).sum()) <= (step.numel() - 1) // 2
    phase = step.new_zeros(step.numel() + 1)
    torch.cumsum(step if forward else -step, 0, out=phase[1:])
    # a laser's points are contiguous: once the phase has crossed a turn, points that jitter
    # back across it stay in the new ring (cummax keeps the rings monotone; the first point's
    # phase is 0, its ring 0)
    r = torch.cummax(torch.floor(phase / (2 * math.pi)).long(), 0).values
    count = r[-1] + 1
    if int(count) > 1:
        r = _refine_splits(elev, r, reach)
    return r, torch.stack([jumps, count]).long()


def _refine_splits(elev: torch.Tensor, r: torch.Tensor, reach: int) -> torch.Tensor:
    """Move each ring boundary to the largest elevation jump within ``reach`` points."""
    n = elev.shape[0]
    starts = torch.nonzero(torch.diff(r)).flatten() + 1  # first point of each new ring
    offsets = torch.arange(-reach, reach + 1, device=elev.device)
    cand = (starts[:, None] + offsets).clamp(1, n - 1)
    jump = (elev[cand] - elev[cand - 1]).abs()  # the elevation jump between each candidate and its predecessor
    best = cand.gather(1, jump.argmax(1, keepdim=True)).flatten()
    best = torch.cummax(best, 0).values  # keep the boundaries in order
    # the ring of point i: the number of boundaries at or before it
    return torch.cumsum(torch.bincount(best, minlength=n)[:n], 0)
