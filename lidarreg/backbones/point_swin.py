"""The Point Swin Transformer backbone of RegFormer++ (Sec. 3.3-3.4, Table 1)."""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from ..layers.embedding import KernelPatchEmbedding
from ..layers.helpers import zero_invalid
from ..layers.pyramid import PyramidLevel
from ..layers.swin import PatchMerging, PointSwinStage
from .base import Backbone
from .set_abstraction import block_first_valid

__all__ = ["PointSwinBackbone"]


class PointSwinBackbone(Backbone):
    """Kernel patch embedding, three Point Swin stages with patch merging, one more merge.

    ``xyz (B,H,W,3)`` -> embedding (stride 4 x 8, 16 channels) -> stage 1 (2 blocks, 2 heads)
    -> merge 2 x 2 -> stage 2 (2 blocks, 32 channels, 4 heads) -> merge 2 x 2 -> stage 3
    (6 blocks, 64 channels, 8 heads) -> merge 1 x 2 to the 4 x 28 level where the
    Bijective Association Transformer works (its 112 tokens are Table 2's K = 112).

    Args:
        embed_kernel, embed_k, embed_max_dist, embed_mlp: :class:`KernelPatchEmbedding`.
        depths, heads: blocks and heads of the three stages (Table 1: 2/2/6, 2/4/8).
        window_size, mlp_ratio, drop_path: of every block (drop_path: stochastic depth,
            Table 1's dropout 0.1).
        use_mask: the projection mask (False: the Table 10 (a) ablation).
        last_stride: stride of the merge into level 3.
        coarse_pool: parameter-free pooling after that merge (a masked max of the features,
            the first valid point of each block): keeps the level-3 grid at 4 x 28 tokens for
            bigger sensors without changing the weights; (1, 1) = none.

    Output channels: ``(C, 2C, 4C, 4C)`` with ``C = embed_mlp[-1]`` (16, 32, 64, 64).
    """

    def __init__(
        self,
        embed_kernel: tuple[int, int] = (9, 15),
        embed_k: int = 32,
        embed_max_dist: float = 0.75,
        embed_mlp: Sequence[int] = (8, 8, 16),
        depths: Sequence[int] = (2, 2, 6),
        heads: Sequence[int] = (2, 4, 8),
        window_size: int | tuple[int, int] = 4,
        mlp_ratio: float = 4.0,
        drop_path: float = 0.1,
        use_mask: bool = True,
        last_stride: tuple[int, int] = (1, 2),
        coarse_pool: tuple[int, int] = (1, 1),
        backend: str | None = None,
    ) -> None:
        super().__init__()
        c = int(embed_mlp[-1])
        self.channels = (c, 2 * c, 4 * c, 4 * c)
        self.embedding = KernelPatchEmbedding(kernel=embed_kernel, k=embed_k, max_dist=embed_max_dist,
                                              mlp=tuple(embed_mlp), backend=backend)
        self.stages = nn.ModuleList(
            PointSwinStage(self.channels[i], depths[i], heads[i], window_size=window_size,
                           mlp_ratio=mlp_ratio, drop_path=drop_path, use_mask=use_mask)
            for i in range(3)
        )
        self.coarse_pool = (int(coarse_pool[0]), int(coarse_pool[1]))
        self.strides = ((4, 8), (8, 16), (16, 32),
                        (16 * int(last_stride[0]) * self.coarse_pool[0], 32 * int(last_stride[1]) * self.coarse_pool[1]))
        self.merges = nn.ModuleList([
            PatchMerging(self.channels[0], self.channels[1]),
            PatchMerging(self.channels[1], self.channels[2]),
            PatchMerging(self.channels[2], self.channels[3], stride=last_stride),
        ])

    def forward(self, xyz: Tensor, mask: Tensor, row_elevation: Tensor | None = None) -> list[PyramidLevel]:
        """``xyz (B,H,W,3)``, ``mask (B,H,W)`` -> four :class:`PyramidLevel`, finest first."""
        feat, pts, valid = self.embedding(xyz, mask)
        xyzs, feats, masks = [], [], []
        for i, stage in enumerate(self.stages):
            feat = stage(feat, valid)
            xyzs.append(pts)
            feats.append(feat)
            masks.append(valid)
            feat, valid, pts = self.merges[i](feat, valid, pts)
        if self.coarse_pool != (1, 1):
            feat, valid, pts = _masked_pool(feat, valid, pts, self.coarse_pool)
        xyzs.append(pts)
        feats.append(feat)
        masks.append(valid)
        return self.levels(xyzs, feats, masks, row_elevation)


def _masked_pool(feat: Tensor, mask: Tensor, xyz: Tensor, stride: tuple[int, int]) -> tuple[Tensor, Tensor, Tensor]:
    """Masked max-pool of (B,H,W,C) features over stride blocks; xyz = the first valid point."""
    sh, sw = stride
    pts, valid, _ = block_first_valid(xyz, mask, stride)
    H, W = mask.shape[1:]
    pad_h, pad_w = (-H) % sh, (-W) % sw
    f = feat.masked_fill(~mask[..., None], float("-inf"))
    if pad_h or pad_w:
        f = F.pad(f, (0, 0, 0, pad_w, 0, pad_h), value=float("-inf"))
    f = rearrange(f, "b (h sh) (w sw) c -> b h w (sh sw) c", sh=sh, sw=sw).amax(-2)
    return zero_invalid(f, valid), valid, pts
