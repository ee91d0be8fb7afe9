"""PointNet++-style set abstraction on the range image (RegFormer++ Table 10 (c)).

The Table 10 (c) ablation replaces the Point Swin Transformer by PointNet++ (Qi et al.
2017). A set-abstraction (SA) level is *sampling*, *grouping* and a *PointNet*:

1. sampling: the level's points are the first valid pixel (row-major) of each
   ``sh x sw`` block of the finer level (:func:`block_first_valid`, the rule of
   :class:`~lidarreg.layers.swin.PatchMerging`): a structured stand-in for farthest point
   sampling that keeps the pyramid an image (``ceil(H / sh) x ceil(W / sw)``);
2. grouping: the ``k`` nearest valid points within ``max_dist`` of each centre, searched
   in the ``kh x kw`` window of the finer level's xyz image around the centre's pixel
   (:func:`lidarreg_ops.window_select_k`, the range-image ball query);
3. PointNet: a shared MLP on ``[p_j - p_i (/ max_dist), f_j]`` for each neighbour,
   max-pooled over the neighbours (Qi et al. 2017, Eq. 1 / Sec. 3.2).

:class:`SetAbstraction` is one such level; :class:`SetAbstractionBackbone` stacks four
(strides 4 x 8, 2 x 2, 2 x 2, 1 x 2 -> the RegFormer++ pyramid). The Point Transformer
backbone reuses :class:`SetAbstraction` as its transition-down layer.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from lidarreg_ops import gather_points, window_select_k

from ..layers.checks import Size2, check_per_level, to_pair
from ..layers.helpers import zero_invalid
from ..layers.pyramid import PyramidLevel
from .base import Backbone, check_backbone_inputs

__all__ = ["SetAbstraction", "SetAbstractionBackbone", "block_first_valid", "cumulative_strides"]


#: per-level strides of the RegFormer++ pyramid (their running product is DEFAULT_STRIDES)
LEVEL_STRIDES: tuple[tuple[int, int], ...] = ((4, 8), (2, 2), (2, 2), (1, 2))


# --------------------------------------------------------------------------- #
# shared helpers of the alternative backbones
# --------------------------------------------------------------------------- #
def cumulative_strides(level_strides: Sequence[Size2]) -> tuple[tuple[int, int], ...]:
    """Running products of per-level strides: ``((4, 8), (2, 2), ...) -> ((4, 8), (8, 16), ...)``."""
    out, sh, sw = [], 1, 1
    for i, s in enumerate(level_strides):
        a, b = to_pair(s, f"level_strides[{i}]")
        sh, sw = sh * a, sw * b
        out.append((sh, sw))
    return tuple(out)


def block_first_valid(xyz: Tensor, mask: Tensor, stride: Size2) -> tuple[Tensor, Tensor, Tensor]:
    """Downsample a point image: the first valid pixel of each stride block.

    The rule of :class:`~lidarreg.layers.swin.PatchMerging`: a block is valid if **any** of its
    pixels is, and its point is the block's first valid pixel in row-major order (a real
    point, so the coarse level is a subset of the fine one). ``H`` / ``W`` that are not
    multiples of the stride give partial last blocks (the pixels that exist), as
    padding at the bottom / right with invalid pixels would.

    Args:
        xyz: ``(B, H, W, 3)`` points (only valid pixels are read).
        mask: ``(B, H, W)`` bool.
        stride: ``(sh, sw)`` or an int.

    Returns:
        ``xyz`` ``(B, h, w, 3)`` (zero where invalid; differentiable w.r.t. the input),
        ``mask`` ``(B, h, w)`` bool and ``pixel`` ``(B, h, w, 2)`` int64: the (row, col)
        of the chosen pixel in the input image (the block's top-left where invalid), with
        ``h = ceil(H / sh)``, ``w = ceil(W / sw)``.
    """
    sh, sw = to_pair(stride, "stride")
    B, H, W = mask.shape
    pad_h, pad_w = (-H) % sh, (-W) % sw
    m = F.pad(mask, (0, pad_w, 0, pad_h), value=False) if pad_h or pad_w else mask
    blocks = rearrange(m, "b (h sh) (w sw) -> b h w (sh sw)", sh=sh, sw=sw)
    valid = blocks.any(dim=-1)
    first = blocks.to(torch.uint8).argmax(dim=-1)  # first maximum = first valid; 0 if none
    h, w = valid.shape[1:]
    rows = torch.arange(h, device=mask.device).view(1, h, 1) * sh + torch.div(first, sw, rounding_mode="floor")
    cols = torch.arange(w, device=mask.device).view(1, 1, w) * sw + first % sw
    flat = (rows * W + cols).reshape(B, h * w, 1)  # a valid block's pixel exists; top-left otherwise
    pts = torch.gather(xyz.reshape(B, H * W, 3), 1, flat.expand(B, h * w, 3)).reshape(B, h, w, 3)
    return zero_invalid(pts, valid), valid, torch.stack([rows, cols], dim=-1)


def _shared_mlp(c_in: int, widths: Sequence[int], norm_layer: Callable[[int], nn.Module] | None,
                act_layer: type[nn.Module]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for c_out in widths:
        layers.append(nn.Linear(c_in, c_out))
        if norm_layer is not None:
            layers.append(norm_layer(c_out))
        layers.append(act_layer())
        c_in = c_out
    return nn.Sequential(*layers)


# --------------------------------------------------------------------------- #
# one set-abstraction level
# --------------------------------------------------------------------------- #
class SetAbstraction(nn.Module):
    """One PointNet++ set-abstraction level on a point image (Qi et al. 2017, Sec. 3.2).

    For each ``sh x sw`` block of the input image, centre ``i`` = its first valid pixel
    (:func:`block_first_valid`); ``N(i)`` = the ``k`` nearest valid pixels of the
    ``kh x kw`` input window around the centre's pixel closer than ``max_dist`` to
    ``p_i`` (``window_select_k``; the centre itself is one of them);
    ``f_i = max_{j in N(i)} MLP([(p_j - p_i) / r, f_j])`` with ``r = max_dist`` if
    ``normalize_xyz`` (and a radius is set), else 1. The MLP is shared (Linear [+ norm]
    + activation per layer). Outputs are zero at invalid centres (and at a valid centre
    without a neighbour, i.e. a point exactly at the origin).

    Invalid input pixels are never neighbours and their xyz / features are never read,
    whatever they hold.

    Args:
        in_channels: feature channels ``C_in`` of the input (0: geometry only).
        mlp: output widths of the shared MLP; the output has ``mlp[-1]`` channels.
        stride: ``(sh, sw)`` block size (an int for square blocks).
        kernel: odd ``(kh, kw)`` search window in the input image.
        k: neighbours per centre.
        max_dist: ball radius in metres (strict); ``None``: plain kNN in the window.
        normalize_xyz: divide the relative coordinates by ``max_dist`` (Pointnet2_PyTorch's
            ``normalize_xyz``; ignored without a radius).
        norm_layer: ``norm_layer(width)`` after each Linear (per neighbour, so padding
            never mixes into valid features); ``None``: no norm. Default ``nn.LayerNorm``.
        act_layer: activation; default ``nn.ReLU``.
        wrap_columns: the search wraps around the azimuth seam.
        backend: ``lidarreg_ops`` backend of ``window_select_k``.

    Forward:
        ``xyz (B, H, W, 3)``, ``mask (B, H, W)`` bool, ``feat (B, H, W, C_in) | None`` ->
        ``(feat (B, h, w, mlp[-1]), xyz (B, h, w, 3), mask (B, h, w))``,
        ``h = ceil(H / sh)``, ``w = ceil(W / sw)``.
    """

    def __init__(
        self,
        in_channels: int,
        mlp: Sequence[int],
        stride: Size2 = (2, 2),
        kernel: Size2 = (5, 9),
        k: int = 16,
        max_dist: float | None = None,
        normalize_xyz: bool = True,
        norm_layer: Callable[[int], nn.Module] | None = nn.LayerNorm,
        act_layer: type[nn.Module] = nn.ReLU,
        wrap_columns: bool = True,
        backend: str | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(in_channels, int) or isinstance(in_channels, bool) or in_channels < 0:
            raise ValueError(f"in_channels must be a non-negative int, got {in_channels!r}")
        widths = tuple(int(c) for c in mlp)
        if not widths or any(c < 1 for c in widths):
            raise ValueError(f"mlp must be a non-empty sequence of positive widths, got {mlp!r}")
        self.stride = to_pair(stride, "stride")
        self.kernel = to_pair(kernel, "kernel")
        if self.kernel[0] % 2 == 0 or self.kernel[1] % 2 == 0:
            raise ValueError(f"kernel sizes must be odd (the window is centred), got {self.kernel}")
        if not isinstance(k, int) or isinstance(k, bool) or k < 1:
            raise ValueError(f"k must be a positive int, got {k!r}")
        if max_dist is not None and not float(max_dist) > 0:
            raise ValueError(f"max_dist must be > 0 or None, got {max_dist!r}")
        self.in_channels = in_channels
        self.out_channels = widths[-1]
        self.k = k
        self.max_dist = None if max_dist is None else float(max_dist)
        self.normalize_xyz = bool(normalize_xyz)
        self.wrap_columns = bool(wrap_columns)
        self.backend = backend
        self.mlp = _shared_mlp(3 + in_channels, widths, norm_layer, act_layer)

    def extra_repr(self) -> str:
        return (f"in_channels={self.in_channels}, out_channels={self.out_channels}, stride={self.stride}, "
                f"kernel={self.kernel}, k={self.k}, max_dist={self.max_dist}, normalize_xyz={self.normalize_xyz}")

    def forward(self, xyz: Tensor, mask: Tensor, feat: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        B, H, W, _ = xyz.shape
        if (feat is None) != (self.in_channels == 0):
            raise ValueError(f"feat of shape (B, H, W, {self.in_channels}) is required iff in_channels > 0")
        if feat is not None and tuple(feat.shape) != (B, H, W, self.in_channels):
            raise ValueError(f"feat must have shape (B, H, W, C_in) = {(B, H, W, self.in_channels)}, "
                             f"got {tuple(feat.shape)}")
        ref = zero_invalid(xyz, mask).contiguous()  # invalid pixels: exactly 0 = never candidates
        center_xyz, center_mask, pixel = block_first_valid(ref, mask, self.stride)
        idx, _ = window_select_k(ref, pixel.contiguous(), center_xyz.contiguous(),
                                 kernel=self.kernel, k=self.k, max_dist=self.max_dist,
                                 wrap=self.wrap_columns, backend=self.backend)
        idx = idx.masked_fill(~center_mask.unsqueeze(-1), -1)  # (B, h, w, k)
        nb_valid = idx >= 0
        rel = gather_points(rearrange(ref, "b h w c -> b (h w) c"), idx) - center_xyz.unsqueeze(-2)
        if self.normalize_xyz and self.max_dist is not None:
            rel = rel / self.max_dist
        if feat is not None:
            f = rearrange(zero_invalid(feat, mask), "b h w c -> b (h w) c")
            rel = torch.cat([rel, gather_points(f, idx).to(rel.dtype)], dim=-1)
        g = self.mlp(rel).masked_fill(~nb_valid.unsqueeze(-1), float("-inf"))  # (B, h, w, k, C)
        out = g.amax(dim=-2)
        has_nb = nb_valid.any(dim=-1)
        return zero_invalid(out, has_nb), center_xyz, center_mask


# --------------------------------------------------------------------------- #
# the backbone
# --------------------------------------------------------------------------- #
class SetAbstractionBackbone(Backbone):
    """PointNet++ backbone (RegFormer++ Table 10 (c)): four :class:`SetAbstraction` levels.

    ``xyz (B,H,W,3)`` -> SA(stride 4 x 8, window 9 x 15, k 32, 0.75 m, MLP 8-8-16) -> level 0
    (16 x 224 x 16 for 64 x 1792) -> SA(2 x 2, 5 x 9, 16, 1.5 m, 32-32-32) -> level 1
    (8 x 112 x 32) -> SA(2 x 2, 5 x 9, 16, 3 m, 64-64-64) -> level 2 (4 x 56 x 64) ->
    SA(1 x 2, 5 x 9, 16, 6 m, 64-64-64) -> level 3 (4 x 28 x 64). Each level groups the
    finer level's points and features (level 0: the raw points, geometry only) in the
    finer level's image; radii double per level (PointNet++'s multi-scale hierarchy),
    level 0 copies the kernel patch embedding's window, k and radius (reference code).
    The paper gives no hyper-parameters for this ablation; these are ours (docs/backbones.md).

    Level points / masks follow :func:`block_first_valid` (first valid pixel of each block,
    valid if any), features are zero at invalid pixels, and invalid input pixels never
    influence valid outputs.

    Args:
        channels: output width of each level (the last width of its MLP).
        mlp_hidden: hidden widths of each level's shared MLP (before ``channels[l]``).
        level_strides: stride of each level w.r.t. the previous one (level 0: the input);
            ``strides`` are their running products.
        kernels: odd search window of each level, in the finer level's image.
        k: neighbours per centre, one per level.
        radii: ball radius of each level in metres (``None``: kNN in the window).
        normalize_xyz: relative coordinates divided by the radius.
        norm_layer, act_layer: of every shared MLP (``None`` norm: none).
        wrap_columns: searches wrap around the azimuth seam.
        backend: ``lidarreg_ops`` backend.

    Forward: ``xyz (B, H, W, 3)``, ``mask (B, H, W)`` bool, ``row_elevation (B, H) | None``
    -> four :class:`~lidarreg.layers.pyramid.PyramidLevel`, level ``l`` of shape
    ``ceil(H / strides[l][0]) x ceil(W / strides[l][1])`` with ``channels[l]`` features.
    """

    def __init__(
        self,
        channels: Sequence[int] = (16, 32, 64, 64),
        mlp_hidden: Sequence[Sequence[int]] = ((8, 8), (32, 32), (64, 64), (64, 64)),
        level_strides: Sequence[Size2] = LEVEL_STRIDES,
        kernels: Sequence[Size2] = ((9, 15), (5, 9), (5, 9), (5, 9)),
        k: Sequence[int] = (32, 16, 16, 16),
        radii: Sequence[float | None] = (0.75, 1.5, 3.0, 6.0),
        normalize_xyz: bool = True,
        norm_layer: Callable[[int], nn.Module] | None = nn.LayerNorm,
        act_layer: type[nn.Module] = nn.ReLU,
        wrap_columns: bool = True,
        backend: str | None = None,
    ) -> None:
        super().__init__()
        self.channels = tuple(int(c) for c in channels)
        n = len(self.channels)
        if n < 1 or any(c < 1 for c in self.channels):
            raise ValueError(f"channels must be positive widths, got {channels!r}")
        self.strides = cumulative_strides(check_per_level("level_strides", level_strides, n))
        hidden = check_per_level("mlp_hidden", mlp_hidden, n)
        kernels = check_per_level("kernels", kernels, n)
        ks = check_per_level("k", k, n)
        radii = check_per_level("radii", radii, n)
        self.sa_layers = nn.ModuleList()
        c_in = 0
        for i in range(n):
            self.sa_layers.append(SetAbstraction(
                c_in, (*hidden[i], self.channels[i]), stride=level_strides[i], kernel=kernels[i], k=ks[i],
                max_dist=radii[i], normalize_xyz=normalize_xyz, norm_layer=norm_layer, act_layer=act_layer,
                wrap_columns=wrap_columns, backend=backend))
            c_in = self.channels[i]

    def forward(self, xyz: Tensor, mask: Tensor, row_elevation: Tensor | None = None) -> list[PyramidLevel]:
        """``xyz (B,H,W,3)``, ``mask (B,H,W)`` -> four :class:`PyramidLevel`, finest first."""
        check_backbone_inputs(xyz, mask, row_elevation)
        feat, pts, valid = None, xyz, mask
        xyzs, feats, masks = [], [], []
        for sa in self.sa_layers:
            feat, pts, valid = sa(pts, valid, feat)
            xyzs.append(pts)
            feats.append(feat)
            masks.append(valid)
        return self.levels(xyzs, feats, masks, row_elevation)
