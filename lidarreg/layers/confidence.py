"""Confidence of a registration: how much of the upright structure the pose lays onto itself,
and how much better it does so than any other placement.

A wrong pose leaves the walls, poles and trunks of the source beside those of the target; a
right one lays them on top of each other. The confidence of a source -> target pose ``T``
compares the bird's-eye-view structure maps (:func:`lidarreg.layers.bev_search.bev_structure_map`)
of the target and of the source moved by ``T``, both in the target frame:

    overlap = sum_cells S_T(u) * D(T)(u),     share = overlap / (min(|S_T|, |T|) + prior)

where ``S_T`` is the moved source's map, ``D(T)`` the target's map (dilated by ``tolerance``
cells if asked: a looser pose keeps more of its overlap, but so does a wrong one), ``|.|`` the
cells of structure of a map and ``prior`` a number of cells that keeps a scan with little
structure (an open field, a quarter of a scan) from scoring high by chance. The share is in
[0, 1]: the fraction of the smaller map's structure that the pose explains. Normalising by
the smaller map makes a cropped scan (half or a quarter of its field of view) score as high
as a full one.

The share alone cannot tell a right pose of two scans that share little (far apart, or a
quarter of a scan) from a wrong pose that lays some structure on other structure by chance
(a street placed one block off, two scans of different places). What tells them apart is
whether the pose has **rivals**: the right pose lays its structure on the target much better
than the source turned or shifted anywhere else does, a wrong one has placements elsewhere
that do about as well. With ``rival`` the largest overlap of the moved source's map turned
about the target's sensor (every ``rival_yaw_step_deg`` over the circle) and shifted (within
``rival_shift`` metres, whole cells), among the placements more than ``exclude_yaw_deg`` or
``exclude_shift`` metres from the pose,

    distinct = min(1, overlap / (margin * max(rival, 1))),    confidence = share * distinct

so a pose keeps its share where it lays at least ``margin`` times the structure of its best
rival, and loses it in proportion where it does not (``rival_shift=0``: no rival search, the
share alone).

It uses nothing of the method that gave ``T``: the same confidence scores the learned networks
and the classical methods (docs/evaluation.md, "Confidence"), and ``confidence >= threshold``
is whether the pose is *accepted*; :data:`DEFAULT_THRESHOLD` was chosen on the calibration
drives of :mod:`lidarreg.evaluation.hard_set` (simulated, never the real test scans).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from lidarreg_ops import shift_overlap

from .bev_search import bev_structure_map, moved_structure_maps, rotate_structure_map
from .checks import check_cloud_pair

__all__ = ["DEFAULT_PRIOR", "DEFAULT_THRESHOLD", "PoseConfidence"]

#: cells of structure added to the normaliser (a map of few cells cannot score high)
DEFAULT_PRIOR = 40.0
#: ``confidence >= DEFAULT_THRESHOLD``: the pose is accepted (docs/evaluation.md)
DEFAULT_THRESHOLD = 0.25


class PoseConfidence(nn.Module):
    """Confidence in [0, 1] of source -> target poses by the structure they lay onto each other
    and by their rivals (see the module docstring).

    Args:
        cell, extent, min_height: of the structure maps (:func:`bev_structure_map`; the BEV
            search's settings: 1 m cells over ``[-40, 40)`` m, 0.3 m of vertical span).
        prior: cells of structure added to the normaliser (:data:`DEFAULT_PRIOR`).
        tolerance: the target's map is dilated by this many cells (0: none, the default; 1: a
            3 x 3 neighbourhood, which lets wrong poses score higher too).
        threshold: ``accept`` is ``confidence >= threshold`` (:data:`DEFAULT_THRESHOLD`).
        rival_shift: metres the rival placements are shifted within (whole cells); 0: no
            rival search (the confidence is the share alone).
        rival_yaw_step_deg: step of the rival placements' yaws over the whole circle.
        exclude_yaw_deg, exclude_shift: placements within both of the pose (degrees, metres)
            are the pose itself, not rivals.
        margin: how many times its best rival's overlap a pose must lay for its full share.

    ``forward(src_xyz (B, N, 3), src_mask (B, N), tgt_xyz (B, M, 3), tgt_mask (B, M),
    transform (B, 4, 4))`` returns the (B,) float confidence; no gradient flows (a score of
    the estimate, not a loss). ``transform (B, K, 4, 4)``, K candidate poses of every pair,
    returns (B, K) (the target's map is drawn once per pair). ``accept(confidence (B,))`` returns the (B,) bool decision.
    """

    def __init__(self, cell: float = 1.0, extent: float = 40.0, min_height: float = 0.3,
                 prior: float = DEFAULT_PRIOR, threshold: float = DEFAULT_THRESHOLD, tolerance: int = 0, *,
                 rival_shift: float = 16.0, rival_yaw_step_deg: float = 3.0, exclude_yaw_deg: float = 10.0,
                 exclude_shift: float = 3.0, margin: float = 2.0) -> None:
        super().__init__()
        if cell <= 0 or extent <= 0 or prior < 0 or not 0.0 <= threshold <= 1.0 or int(tolerance) < 0:
            raise ValueError(f"PoseConfidence: cell and extent must be positive, prior and tolerance >= 0 and "
                             f"threshold in [0, 1], got cell={cell}, extent={extent}, prior={prior}, "
                             f"tolerance={tolerance}, threshold={threshold}")
        if rival_shift < 0 or rival_yaw_step_deg <= 0 or exclude_yaw_deg < 0 or exclude_shift < 0 or margin <= 0:
            raise ValueError(f"PoseConfidence: rival_shift, exclude_yaw_deg and exclude_shift must be >= 0, "
                             f"rival_yaw_step_deg and margin positive, got rival_shift={rival_shift}, "
                             f"rival_yaw_step_deg={rival_yaw_step_deg}, exclude_yaw_deg={exclude_yaw_deg}, "
                             f"exclude_shift={exclude_shift}, margin={margin}")
        self.tolerance = int(tolerance)
        self.cell, self.extent, self.min_height = float(cell), float(extent), float(min_height)
        self.prior, self.threshold = float(prior), float(threshold)
        self.rival_cells = int(math.ceil(rival_shift / cell - 1e-9))
        self.exclude_cells = int(math.floor(exclude_shift / cell + 1e-9))
        self.exclude_yaw = math.radians(exclude_yaw_deg)
        self.margin = float(margin)
        n = max(int(round(360.0 / rival_yaw_step_deg)), 1)
        yaws = torch.arange(n, dtype=torch.float64) * (2 * math.pi / n) - math.pi
        self.register_buffer("rival_yaws", yaws.float(), persistent=False)

    def extra_repr(self) -> str:
        rivals = (f", rival_shift={self.rival_cells * self.cell}, rival_yaws={self.rival_yaws.numel()}, "
                  f"exclude=({math.degrees(self.exclude_yaw):g} deg, {self.exclude_cells * self.cell} m), "
                  f"margin={self.margin}" if self.rival_cells else "")
        return (f"cell={self.cell}, extent={self.extent}, min_height={self.min_height}, prior={self.prior}, "
                f"tolerance={self.tolerance}, threshold={self.threshold}{rivals}")

    @torch.no_grad()
    def forward(self, src_xyz: Tensor, src_mask: Tensor, tgt_xyz: Tensor, tgt_mask: Tensor,
                transform: Tensor, *, above: Tensor | None = None, target_map: Tensor | None = None) -> Tensor:
        """See the class docstring.

        ``target_map``: the target's (B, G, G) structure map from :meth:`target_map`, for a caller
        that scores several poses against one target in separate calls (None: drawn here).

        ``above``: optional scores of the shape of the result. A pose whose share (an upper
        bound of its confidence) is at most its entry skips the rival search and returns its
        share: then the result is at most ``above`` wherever the confidence is, so every
        ``result > above`` is decided exactly, and the result is the confidence wherever it
        is above. For a caller that only compares (the refiner's fallback).
        """
        check_cloud_pair(src_xyz, src_mask, tgt_xyz, tgt_mask)
        B = src_xyz.shape[0]
        if transform.shape[-2:] != (4, 4) or transform.ndim not in (3, 4) or transform.shape[0] != B \
                or tgt_xyz.shape[0] != B:
            raise ValueError(f"transform must be (B, 4, 4) or (B, K, 4, 4) with B = {B} and the clouds one batch, "
                             f"got transform {tuple(transform.shape)}, source {tuple(src_xyz.shape)}, "
                             f"target {tuple(tgt_xyz.shape)}")
        K = transform.shape[1] if transform.ndim == 4 else 1  # candidates per pair: the target's map once
        smap, finite = moved_structure_maps(src_xyz, src_mask, transform.reshape(B, K, 4, 4), cell=self.cell,
                                            extent=self.extent, min_height=self.min_height)
        tmap = self.target_map(tgt_xyz, tgt_mask) if target_map is None else target_map
        if tuple(tmap.shape) != (B, *smap.shape[1:]):
            raise ValueError(f"target_map must be the ({B}, {smap.shape[1]}, {smap.shape[2]}) map of target_map(), "
                             f"got {tuple(tmap.shape)}")
        if K > 1:
            tmap = tmap.repeat_interleave(K, 0)
        k = 2 * self.tolerance + 1
        near = torch.nn.functional.max_pool2d(tmap[:, None], k, stride=1, padding=self.tolerance)[:, 0]
        overlap = (smap * near).flatten(1).sum(1)
        smaller = torch.minimum(smap.flatten(1).sum(1), tmap.flatten(1).sum(1))
        conf = (overlap / (smaller + self.prior).clamp_min(1e-6)).clamp(0.0, 1.0)
        if self.rival_cells:
            rivals = torch.zeros_like(overlap)
            need = torch.ones_like(finite)
            if above is not None:
                if tuple(above.shape) != ((B, K) if transform.ndim == 4 else (B,)):
                    raise ValueError(f"above must have the shape of the result, {(B, K) if transform.ndim == 4 else (B,)}, "
                                     f"got {tuple(above.shape)}")
                need = conf > above.detach().float().reshape(-1).to(conf.device)
            idx = need.nonzero().squeeze(1)
            if idx.numel():
                rivals[idx] = self.rivals(smap[idx], near[idx])
            distinct = (overlap / (self.margin * rivals.clamp_min(1.0))).clamp(max=1.0)
            conf = torch.where(need, conf * distinct, conf)
        conf = torch.where(finite, conf, torch.zeros_like(conf))
        return conf.view(B, K) if transform.ndim == 4 else conf

    @torch.no_grad()
    def target_map(self, tgt_xyz: Tensor, tgt_mask: Tensor) -> Tensor:
        """The targets' structure maps that :meth:`forward` compares the moved sources with:
        (B, M, 3) points, (B, M) mask -> (B, G, G)."""
        return bev_structure_map(tgt_xyz, tgt_mask, cell=self.cell, extent=self.extent, min_height=self.min_height)

    def rivals(self, smap: Tensor, tmap: Tensor) -> Tensor:
        """The largest overlap of the rival placements: (B, G, G) structure maps of the moved
        source and of the target (the target's frame) -> (B,) cells of structure. The rivals are
        the moved source's map turned about the map's centre (the target's sensor) by every
        ``rival_yaws`` and shifted by whole cells within ``rival_shift``, less the placements
        within ``exclude_yaw_deg`` and ``exclude_shift`` of the pose (the pose itself)."""
        yaws, S = self.rival_yaws.to(smap.device), self.rival_cells
        score = shift_overlap(tmap > 0, rotate_structure_map(smap, yaws.expand(smap.shape[0], -1)), S)  # (B, Y, 2S+1, 2S+1)
        d = torch.arange(-S, S + 1, device=smap.device).abs() <= self.exclude_cells
        same = (yaws.abs() < self.exclude_yaw)[:, None, None] & d[:, None] & d[None]
        return score.masked_fill(same, -1).flatten(1).amax(1).float()

    def accept(self, confidence: Tensor) -> Tensor:
        """(B,) bool: ``confidence >= threshold``."""
        return confidence >= self.threshold
