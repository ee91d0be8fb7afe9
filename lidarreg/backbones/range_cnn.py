"""A 2D CNN on the range image (RegFormer++ Table 10 (b): "replaced by 2D CNN").

The ablation keeps the pyramid ("the same downsampling scale", Sec. 4.5) and replaces the
Point Swin Transformer by convolutions on the projected pseudo image. Input channels are
the point coordinates and their range (zero at empty pixels), optionally the mask. A stem
of strided convolutions reaches stride 4 x 8 (level 0), then one strided convolution per
level (2 x 2, 2 x 2, 1 x 2) and residual blocks give levels 1-3.

Every convolution here is a :class:`RangeConv`: channels-last, **circular** padding along
the columns (the azimuth wraps around 360 degrees), **zero** padding along the rows (the
top and bottom beams do not touch), a kernel of ``stride + 2 * halo`` so that output pixel
``(i, j)`` sees exactly its stride block ``[sh i, sh (i+1)) x [sw j, sw (j+1))`` plus a halo
of context on every side (a 3 x 3 / stride 2 convolution would be centred half a pixel off
the block whose points define the level), and the projection mask: inputs are zeroed at
invalid pixels, an output pixel is valid if any pixel of its block is, and outputs are zeroed
where invalid after every layer. Invalid pixels therefore contribute exact zeros (like the
image border) and whatever they hold never reaches a valid output.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..layers.checks import Size2, check_per_level, to_pair
from ..layers.helpers import zero_invalid
from ..layers.masks import downsample_mask
from ..layers.pyramid import PyramidLevel
from .base import Backbone, check_backbone_inputs
from .set_abstraction import block_first_valid, cumulative_strides

__all__ = ["RangeCNNBackbone", "RangeConv", "RangeResidualBlock"]



class RangeConv(nn.Module):
    """Masked, block-aligned 2D convolution on a channels-last range image.

    ``y[i, j] = conv(x)`` over rows ``[sh i - hh, sh (i+1) + hh)`` and columns
    ``[sw j - hw, sw (j+1) + hw)`` (kernel ``(sh + 2 hh, sw + 2 hw)``), then zeroed where the
    output mask (``any`` over the block, :func:`~lidarreg.layers.masks.downsample_mask`) is False.

    Padding: ``H`` / ``W`` not multiples of the stride are first padded at the bottom /
    right with invalid (zero) pixels to ``ceil(H / sh) * sh`` x ``ceil(W / sw) * sw`` (the
    output is ``ceil(H / sh) x ceil(W / sw)``); then the halo is zero-padded along the
    rows and circularly padded along the columns (``wrap_columns``; zero otherwise). With
    a non-multiple ``W`` the wrapped seam thus carries ``(-W) % sw`` empty columns, as if
    the scan had a gap of less than one output pixel there.

    Args:
        in_channels, out_channels: ``C_in``, ``C_out``.
        stride: ``(sh, sw)`` or an int. Default 1.
        halo: ``(hh, hw)`` context pixels on each side of the block. Default 1 (a 3 x 3
            kernel at stride 1, 4 x 4 at stride 2 x 2).
        bias: bias of the convolution.
        wrap_columns: circular padding along ``W``.

    Forward: ``x (B, H, W, C_in)``, ``mask (B, H, W)`` bool -> ``(y (B, h, w, C_out),
    mask (B, h, w))``.
    """

    def __init__(self, in_channels: int, out_channels: int, stride: Size2 = 1, halo: Size2 = 1,
                 bias: bool = True, wrap_columns: bool = True) -> None:
        super().__init__()
        self.stride = to_pair(stride, "stride")
        self.halo = to_pair(halo, "halo", allow_zero=True)
        self.wrap_columns = bool(wrap_columns)
        kernel = (self.stride[0] + 2 * self.halo[0], self.stride[1] + 2 * self.halo[1])
        self.conv = nn.Conv2d(in_channels, out_channels, kernel, stride=self.stride, padding=0, bias=bias)

    def extra_repr(self) -> str:
        return f"halo={self.halo}, wrap_columns={self.wrap_columns}"

    def forward(self, x: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        sh, sw = self.stride
        hh, hw = self.halo
        H, W = mask.shape[1:]
        pad_h, pad_w = (-H) % sh, (-W) % sw
        x = zero_invalid(x, mask)
        out_mask = downsample_mask(mask, self.stride, "any")
        x = x.permute(0, 3, 1, 2)  # (B, C, H, W)
        if pad_h or pad_w:
            x = F.pad(x, (0, pad_w, 0, pad_h))
        if hw:
            if self.wrap_columns:
                x = F.pad(x, (hw, hw, 0, 0), mode="circular")
            else:
                x = F.pad(x, (hw, hw, 0, 0))
        if hh:
            x = F.pad(x, (0, 0, hh, hh))
        y = self.conv(x).permute(0, 2, 3, 1)
        return zero_invalid(y, out_mask), out_mask


class _ConvNormAct(nn.Module):
    """:class:`RangeConv` -> per-pixel norm -> activation -> zero at invalid pixels."""

    def __init__(self, c_in: int, c_out: int, stride: Size2, halo: Size2, norm_layer, act_layer, wrap_columns: bool,
                 act: bool = True) -> None:
        super().__init__()
        self.conv = RangeConv(c_in, c_out, stride, halo, bias=norm_layer is None, wrap_columns=wrap_columns)
        self.norm = norm_layer(c_out) if norm_layer is not None else nn.Identity()
        self.act = act_layer() if act else nn.Identity()

    def forward(self, x: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        y, m = self.conv(x, mask)
        return zero_invalid(self.act(self.norm(y)), m), m


class RangeResidualBlock(nn.Module):
    """ResNet basic block of two :class:`RangeConv` (stride 1): ``act(x + norm(conv(act(norm(conv(x))))))``.

    Args:
        channels: ``C`` (in and out).
        halo: of both convolutions (1: 3 x 3 kernels).
        norm_layer: ``norm_layer(C)`` on channels-last pixels (default ``nn.LayerNorm``;
            per pixel, so statistics never mix invalid pixels in); ``None``: no norm.
        act_layer: default ``nn.ReLU``.
        wrap_columns: circular padding along the columns.

    Forward: ``x (B, H, W, C)``, ``mask (B, H, W)`` -> ``(B, H, W, C)``, zero where invalid.
    """

    def __init__(self, channels: int, halo: Size2 = 1, norm_layer: Callable[[int], nn.Module] | None = nn.LayerNorm,
                 act_layer: type[nn.Module] = nn.ReLU, wrap_columns: bool = True) -> None:
        super().__init__()
        self.conv1 = _ConvNormAct(channels, channels, 1, halo, norm_layer, act_layer, wrap_columns)
        self.conv2 = _ConvNormAct(channels, channels, 1, halo, norm_layer, act_layer, wrap_columns, act=False)
        self.act = act_layer()

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        y, _ = self.conv1(x, mask)
        y, _ = self.conv2(y, mask)
        return zero_invalid(self.act(zero_invalid(x, mask) + y), mask)


class RangeCNNBackbone(Backbone):
    """2D CNN backbone on the range image (RegFormer++ Table 10 (b)).

    Input ``(B, H, W, 3 [+1] [+1])``: x, y, z [, range ``|p|``] [, mask], zero at invalid
    pixels. Stem: :class:`RangeConv` + norm + activation at strides ``stem_strides``
    (default 1 x 2, 2 x 2, 2 x 2 -> 4 x 8; widths ``(*stem_hidden, channels[0])`` =
    8, 16, 16), then ``depths[0]`` residual blocks -> level 0 (16 x 224 x 16 for 64 x
    1792). Level ``l >= 1``: a strided :class:`RangeConv` (``level_strides[l-1]``: 2 x 2,
    2 x 2, 1 x 2) to ``channels[l]`` + norm + activation, then ``depths[l]``
    :class:`RangeResidualBlock` -> 8 x 112 x 32, 4 x 56 x 64, 4 x 28 x 64. The paper gives
    no hyper-parameters for this ablation; these are ours (docs/backbones.md).

    Level masks are ``any`` over each stride block of the input mask (what the
    convolutions produce); level points are the first valid pixel of each block, applied
    level by level (:func:`~lidarreg.backbones.set_abstraction.block_first_valid`, the
    :class:`~lidarreg.layers.swin.PatchMerging` rule). Sizes that are not multiples of the
    strides are padded per layer (see :class:`RangeConv`): level ``l`` is
    ``ceil(H / strides[l][0]) x ceil(W / strides[l][1])``.

    Args:
        channels: width of each level (default ``(16, 32, 64, 64)``).
        stem_strides: strides of the stem convolutions; their product is level 0's stride.
        stem_hidden: widths of all but the last stem convolution (which has ``channels[0]``).
        level_strides: stride of the first convolution of levels 1.. w.r.t. the previous level.
        depths: residual blocks per level (default 1 each).
        halo: context pixels on each side of every convolution's block (default 1).
        use_range: add the range channel ``|p|``.
        mask_channel: add the mask as a (0 / 1) channel.
        norm_layer: per-pixel norm after every convolution (``nn.LayerNorm`` over the
            channels; BatchNorm is not offered: its batch statistics would include the
            zeroed invalid pixels); ``None``: none (the convolutions then have biases).
        act_layer: default ``nn.ReLU``.
        wrap_columns: circular padding along the columns (the azimuth wraps).

    Forward: ``xyz (B, H, W, 3)``, ``mask (B, H, W)`` bool, ``row_elevation (B, H) | None``
    -> four :class:`~lidarreg.layers.pyramid.PyramidLevel`, finest first.
    """

    def __init__(
        self,
        channels: Sequence[int] = (16, 32, 64, 64),
        stem_strides: Sequence[Size2] = ((1, 2), (2, 2), (2, 2)),
        stem_hidden: Sequence[int] = (8, 16),
        level_strides: Sequence[Size2] = ((2, 2), (2, 2), (1, 2)),
        depths: Sequence[int] = (1, 1, 1, 1),
        halo: Size2 = 1,
        use_range: bool = True,
        mask_channel: bool = False,
        norm_layer: Callable[[int], nn.Module] | None = nn.LayerNorm,
        act_layer: type[nn.Module] = nn.ReLU,
        wrap_columns: bool = True,
    ) -> None:
        super().__init__()
        self.channels = tuple(int(c) for c in channels)
        n = len(self.channels)
        if n < 1 or any(c < 1 for c in self.channels):
            raise ValueError(f"channels must be positive widths, got {channels!r}")
        stem_strides = [to_pair(s, f"stem_strides[{i}]") for i, s in enumerate(stem_strides)]
        if not stem_strides:
            raise ValueError("stem_strides must hold at least one stride")
        stem_hidden = [int(c) for c in stem_hidden]
        if len(stem_hidden) != len(stem_strides) - 1:
            raise ValueError(f"stem_hidden must have len(stem_strides) - 1 = {len(stem_strides) - 1} widths, "
                             f"got {len(stem_hidden)}")
        level_strides = check_per_level("level_strides", level_strides, n - 1)
        depths = [int(d) for d in check_per_level("depths", depths, n)]
        if any(d < 0 for d in depths):
            raise ValueError(f"depths must be non-negative, got {depths}")
        stem_stride = (math.prod(s[0] for s in stem_strides), math.prod(s[1] for s in stem_strides))
        self.strides = cumulative_strides([stem_stride, *level_strides])
        self.level_strides = (stem_stride, *(to_pair(s, "level_strides") for s in level_strides))
        self.use_range = bool(use_range)
        self.mask_channel = bool(mask_channel)
        self.in_channels = 3 + self.use_range + self.mask_channel

        widths = [*stem_hidden, self.channels[0]]
        c = self.in_channels
        self.stem = nn.ModuleList()
        for s, w in zip(stem_strides, widths):
            self.stem.append(_ConvNormAct(c, w, s, halo, norm_layer, act_layer, wrap_columns))
            c = w
        self.downs = nn.ModuleList(
            _ConvNormAct(self.channels[i], self.channels[i + 1], level_strides[i], halo, norm_layer, act_layer,
                         wrap_columns)
            for i in range(n - 1)
        )
        self.blocks = nn.ModuleList(
            nn.ModuleList(RangeResidualBlock(self.channels[i], halo, norm_layer, act_layer, wrap_columns)
                          for _ in range(depths[i]))
            for i in range(n)
        )

    def input_image(self, xyz: Tensor, mask: Tensor) -> Tensor:
        """``(B, H, W, in_channels)``: x, y, z [, range] [, mask], zero at invalid pixels."""
        p = zero_invalid(xyz, mask)
        parts = [p]
        if self.use_range:
            parts.append(torch.linalg.vector_norm(p, dim=-1, keepdim=True))
        if self.mask_channel:
            parts.append(mask.unsqueeze(-1).to(p.dtype))
        return torch.cat(parts, dim=-1)

    def forward(self, xyz: Tensor, mask: Tensor, row_elevation: Tensor | None = None) -> list[PyramidLevel]:
        """``xyz (B,H,W,3)``, ``mask (B,H,W)`` -> four :class:`PyramidLevel`, finest first."""
        check_backbone_inputs(xyz, mask, row_elevation)
        x, m = self.input_image(xyz, mask), mask
        for layer in self.stem:
            x, m = layer(x, m)
        pts, valid = zero_invalid(xyz, mask), mask
        xyzs, feats, masks = [], [], []
        for i, blocks in enumerate(self.blocks):
            if i > 0:
                x, m = self.downs[i - 1](x, m)
            for blk in blocks:
                x = blk(x, m)
            pts, valid, _ = block_first_valid(pts, valid, self.level_strides[i])
            xyzs.append(pts)
            feats.append(x)
            masks.append(valid)
        return self.levels(xyzs, feats, masks, row_elevation)
