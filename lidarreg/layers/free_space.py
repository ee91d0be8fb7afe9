"""Free-space check of candidate poses: does the moved source put structure where the target saw through?

A wrong placement of two scans that share little (tens of metres apart, across a turn) can lay
as much upright structure onto the target's as the right one: streets look alike. It differs in
what it puts where the target's lasers passed: the target saw free space up to its farthest
return in every direction, and a wrong placement sets source structure there. The check counts,
for each candidate source -> target pose, the structure cells of the moved source that lie on
the target's (``overlap``) and those that lie nearer the target's sensor than its farthest
return in their direction, less a margin (``violations``: a cell on the target's own structure
counts too where the target saw farther beside it), and scores
``overlap / (overlap + violations + prior)`` (``score="margin"``: ``overlap - free_weight *
free``, ``free`` the violations off the target's own structure, in cells). Both ways (the
default): the same counts of the target moved onto the source by the inverse pose are added
to both, so that a placement that
lays the source where the target saw through, or the target where the source saw through,
scores low, and the score of a pose is that of its inverse with the scans swapped.

On the far-search candidates of the 180 pairs 20-40 m apart of three calibration and three
validation drives, choosing where the confidence doubts every candidate, it picks a right
placement for all 179 pairs that have one both ways (one way: 177), where the confidence (the
placement without a rival) alone picks 166 (docs/bev_search.md, "The free-space pick").
``BEVPoseSearch(pick=FreeSpaceCheck(), pick_below=...)`` and ``bev_far_judge = "free_space"``
in the recipes use it; the bundled weights let it choose where the confidence doubts every
candidate (``bev_pick_below = 0.25``, ``prior = 10``, both ways), on maps as wide as the far
search's (``extent = 60``, ``bev_free_space_extent``): the structure that tells the placements
of scans 20-40 m apart from each other often lies beyond 40 m of the target's sensor.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..geometry import se3_inverse
from .bev_search import bev_structure_map, moved_structure_maps, seen_free_map
from .checks import check_cloud_pair

__all__ = ["FreeSpaceCheck"]


class FreeSpaceCheck(nn.Module):
    """Scores of candidate poses by the structure they lay onto the target against the
    structure they put into the target's seen free space (see the module docstring).

    Args:
        cell, extent, min_height: of the structure maps (:func:`bev_structure_map`; the BEV
            search's: 1 m cells over ``[-40, 40)`` m, 0.3 m of vertical span).
        bins: azimuth bins of the target's free range (the farthest return in each).
        margin: metres a structure cell must lie nearer than the free range to violate it.
        prior: cells added to the score's denominator, so that a pose laying few cells scores
            low whatever their share (1: the bare ratio).
        both_ways: also count the target moved onto the source by the inverse pose (False: the
            moved source against the target's free space only).
        score: ``"ratio"``, ``overlap / (overlap + violations + prior)`` in [0, 1); or
            ``"margin"``, ``overlap - free_weight * free`` in cells, ``free`` the moved source's
            structure cells in the target's seen free space off the target's own structure
            (the correlation of ``BEVPoseSearch(far_free_candidates=...)``, for a pose).
        free_weight: the weight of those cells in the ``"margin"`` score.

    ``forward(src_xyz (B, N, 3), src_mask (B, N), tgt_xyz (B, M, 3), tgt_mask (B, M),
    transforms (B, K, 4, 4))`` -> (B, K) scores (a non-finite pose scores 0, or -inf by the
    margin); no gradient. The points are in their sensors' frames (the target's sensor at its
    origin).
    """

    def __init__(self, cell: float = 1.0, extent: float = 40.0, min_height: float = 0.3, *, bins: int = 720,
                 margin: float = 2.0, prior: float = 1.0, both_ways: bool = True, score: str = "ratio",
                 free_weight: float = 0.5) -> None:
        super().__init__()
        if score not in ("ratio", "margin") or free_weight < 0:
            raise ValueError(f"FreeSpaceCheck: score must be 'ratio' or 'margin' and free_weight >= 0, got "
                             f"score={score!r}, free_weight={free_weight}")
        self.score, self.free_weight = score, float(free_weight)
        if cell <= 0 or extent <= 0 or bins < 1 or margin < 0 or prior <= 0:
            raise ValueError(f"FreeSpaceCheck: cell, extent, bins and prior must be positive and margin >= 0, got "
                             f"cell={cell}, extent={extent}, bins={bins}, margin={margin}, prior={prior}")
        self.cell, self.extent, self.min_height = float(cell), float(extent), float(min_height)
        self.bins, self.margin, self.prior = int(bins), float(margin), float(prior)
        self.both_ways = bool(both_ways)

    def extra_repr(self) -> str:
        return (f"cell={self.cell}, extent={self.extent}, min_height={self.min_height}, bins={self.bins}, "
                f"margin={self.margin}, prior={self.prior}, both_ways={self.both_ways}"
                + (f", score={self.score!r}, free_weight={self.free_weight}" if self.score != "ratio" else ""))

    def _counts(self, src_xyz: Tensor, src_mask: Tensor, tgt_xyz: Tensor, tgt_mask: Tensor,
                transforms: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(overlap (B, K), violations (B, K), finite (B, K)) of the sources moved onto the targets;
        with ``score="margin"`` the violations off the target's own structure (``free``)."""
        B, K = transforms.shape[:2]
        kw = dict(cell=self.cell, extent=self.extent, min_height=self.min_height)
        smap, finite = moved_structure_maps(src_xyz, src_mask, transforms, **kw)
        smap = (smap > 0).view(B, K, *smap.shape[1:])  # (B, K, G, G)
        tmap = bev_structure_map(tgt_xyz.detach().float(), tgt_mask, **kw) > 0  # (B, G, G), for every candidate
        seen_free = seen_free_map(tgt_xyz, tgt_mask, cell=self.cell, extent=self.extent, bins=self.bins,
                                  margin=self.margin)
        overlap = (smap & tmap[:, None]).flatten(2).sum(2).float()
        if self.score == "margin":
            seen_free = seen_free & ~tmap
        violations = (smap & seen_free[:, None]).flatten(2).sum(2).float()
        return overlap, violations, finite.view(B, K)

    @torch.no_grad()
    def forward(self, src_xyz: Tensor, src_mask: Tensor, tgt_xyz: Tensor, tgt_mask: Tensor,
                transforms: Tensor) -> Tensor:
        check_cloud_pair(src_xyz, src_mask, tgt_xyz, tgt_mask)
        B = src_xyz.shape[0]
        if transforms.ndim != 4 or transforms.shape[0] != B or transforms.shape[-2:] != (4, 4):
            raise ValueError(f"transforms must be (B, K, 4, 4) with B = {B}, got {tuple(transforms.shape)}")
        overlap, violations, finite = self._counts(src_xyz, src_mask, tgt_xyz, tgt_mask, transforms)
        if self.both_ways:
            inverse = se3_inverse(transforms.detach().float())  # target -> source (a non-finite pose stays so)
            back_overlap, back_violations, _ = self._counts(tgt_xyz, tgt_mask, src_xyz, src_mask, inverse)
            overlap, violations = overlap + back_overlap, violations + back_violations
        if self.score == "margin":  # the violations off the target's structure, weighted
            return torch.where(finite, overlap - self.free_weight * violations, float("-inf"))
        score = overlap / (overlap + violations + self.prior)
        return torch.where(finite, score, 0.0)
