"""Point Transformer backbone (RegFormer++ Table 10 (d); Zhao et al. 2021).

The ablation replaces the Point Swin Transformer "with an existing 3D transformer"
(Point Transformer, Zhao et al., ICCV 2021). Its two layers, on the range-image pyramid:

* **Point Transformer layer** (Zhao et al. Eq. 3-4): vector self-attention over the local
  neighbourhood ``N(i)`` of each point,
  ``y_i = sum_{j in N(i)} rho(gamma(phi(x_i) - psi(x_j) + delta_ij)) * (alpha(x_j) + delta_ij)``,
  with the position encoding ``delta_ij = theta(p_i - p_j)`` (two Linear layers and a
  ReLU), ``gamma`` an MLP producing per-channel attention weights (shared by
  ``share_channels`` groups of channels, as the authors' code), and ``rho`` the softmax
  over the neighbours. ``N(i)``: the ``k = 16`` nearest valid points in the ``5 x 9``
  window of the level image around ``i`` (:func:`lidarreg_ops.window_select_k`; Zhao et al.
  use kNN with k = 16, here restricted to the window, which is what makes it an image op).
* **Transition down**: sampling + kNN grouping + ``Linear`` + norm + ReLU + local max-pool
  (Zhao et al. Fig. 4c), i.e. a :class:`~lidarreg.backbones.set_abstraction.SetAbstraction`
  with a one-layer MLP and no radius; the sampling is the first valid pixel of each stride
  block instead of farthest point sampling, so the levels stay images.

Where the authors use BatchNorm we use a per-point ``nn.LayerNorm``: batch statistics
would mix the invalid pixels (and the padded neighbour slots) into valid features.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from einops import rearrange
from torch import Tensor, nn

from lidarreg_ops import gather_points, window_select_k

from ..layers.checks import Size2, check_per_level, to_pair
from ..layers.helpers import zero_invalid
from ..layers.pyramid import PyramidLevel
from .base import Backbone, check_backbone_inputs
from .set_abstraction import LEVEL_STRIDES, SetAbstraction, cumulative_strides

__all__ = ["PointTransformerBackbone", "PointTransformerBlock", "PointTransformerLayer", "image_neighbours"]



def image_neighbours(xyz: Tensor, mask: Tensor, kernel: Size2, k: int, max_dist: float | None = None,
                     wrap_columns: bool = True, backend: str | None = None) -> Tensor:
    """The ``k`` nearest valid points of every pixel in its ``kh x kw`` window.

    Args:
        xyz: ``(B, h, w, 3)`` level points (read only where valid).
        mask: ``(B, h, w)`` bool.
        kernel: odd window ``(kh, kw)``.
        k: neighbours; ``max_dist``: strict radius (``None``: none).
        wrap_columns: windows wrap around the azimuth seam.
        backend: ``lidarreg_ops`` backend.

    Returns:
        ``(B, h, w, k)`` int64 flat indices ``row * w + col``, -1 padded; all -1 at invalid
        pixels. A valid pixel is its own nearest neighbour (distance 0).
    """
    B, h, w = mask.shape
    ref = zero_invalid(xyz, mask).contiguous()
    rows = torch.arange(h, device=xyz.device).view(h, 1).expand(h, w)
    cols = torch.arange(w, device=xyz.device).view(1, w).expand(h, w)
    centers = torch.stack([rows, cols], dim=-1).unsqueeze(0).expand(B, h, w, 2).contiguous()
    idx, _ = window_select_k(ref, centers, ref, kernel=to_pair(kernel, "kernel"), k=k, max_dist=max_dist,
                             wrap=wrap_columns, backend=backend)
    return idx.masked_fill(~mask.unsqueeze(-1), -1)


class PointTransformerLayer(nn.Module):
    """Local vector self-attention of Point Transformer (Zhao et al. 2021, Eq. 3-4).

    ``y_i = sum_j softmax_j(gamma(phi(x_i) - psi(x_j) + delta_ij)) * (alpha(x_j) + delta_ij)``
    over the neighbours ``j`` of :func:`image_neighbours`; ``phi``, ``psi``, ``alpha``:
    ``Linear(C, C)``; ``delta_ij = theta(p_i - p_j)`` with
    ``theta = Linear(3, pos_hidden) -> ReLU -> Linear(pos_hidden, C)``;
    ``gamma = Linear(C, C / s) [-> norm] -> ReLU -> Linear(C / s, C / s)`` gives ``C / s``
    weights per neighbour, weight ``c`` shared by channels ``c, c + C/s, ...``
    (``s = share_channels``, the authors' ``share_planes``). The softmax runs over the
    valid neighbours only; a pixel without neighbours (invalid) gets 0.

    Args:
        dim: channels ``C`` (divisible by ``share_channels``).
        kernel: odd neighbourhood window ``(kh, kw)`` in the level image. Default ``(5, 9)``.
        k: neighbours. Default 16 (Zhao et al.).
        max_dist: neighbourhood radius in metres; ``None`` (default): kNN in the window.
        share_channels: channels sharing one attention weight. Default 8 (authors' code).
        pos_hidden: hidden width of ``theta``. Default 3 (authors' code).
        norm_layer: norm inside ``gamma`` (``None``: none). Default ``nn.LayerNorm``.
        wrap_columns, backend: of the neighbour search.

    Forward: ``x (B, h, w, C)``, ``xyz (B, h, w, 3)``, ``mask (B, h, w)``,
    ``idx (B, h, w, k) | None`` (precomputed :func:`image_neighbours`) -> ``(B, h, w, C)``.
    """

    def __init__(
        self,
        dim: int,
        kernel: Size2 = (5, 9),
        k: int = 16,
        max_dist: float | None = None,
        share_channels: int = 8,
        pos_hidden: int = 3,
        norm_layer: Callable[[int], nn.Module] | None = nn.LayerNorm,
        wrap_columns: bool = True,
        backend: str | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(dim, int) or dim < 1:
            raise ValueError(f"dim must be a positive int, got {dim!r}")
        if not isinstance(share_channels, int) or share_channels < 1 or dim % share_channels:
            raise ValueError(f"share_channels must be a positive divisor of dim={dim}, got {share_channels!r}")
        if not isinstance(k, int) or isinstance(k, bool) or k < 1:
            raise ValueError(f"k must be a positive int, got {k!r}")
        self.kernel = to_pair(kernel, "kernel")
        if self.kernel[0] % 2 == 0 or self.kernel[1] % 2 == 0:
            raise ValueError(f"kernel sizes must be odd (the window is centred), got {self.kernel}")
        self.dim = dim
        self.k = k
        self.max_dist = None if max_dist is None else float(max_dist)
        self.share_channels = share_channels
        self.wrap_columns = bool(wrap_columns)
        self.backend = backend
        wdim = dim // share_channels
        self.phi = nn.Linear(dim, dim)
        self.psi = nn.Linear(dim, dim)
        self.alpha = nn.Linear(dim, dim)
        self.theta = nn.Sequential(nn.Linear(3, pos_hidden), nn.ReLU(), nn.Linear(pos_hidden, dim))
        self.gamma = nn.Sequential(
            nn.Linear(dim, wdim),
            norm_layer(wdim) if norm_layer is not None else nn.Identity(),
            nn.ReLU(),
            nn.Linear(wdim, wdim),
        )

    def extra_repr(self) -> str:
        return (f"dim={self.dim}, kernel={self.kernel}, k={self.k}, max_dist={self.max_dist}, "
                f"share_channels={self.share_channels}")

    def neighbours(self, xyz: Tensor, mask: Tensor) -> Tensor:
        """:func:`image_neighbours` with this layer's window, ``k`` and radius."""
        return image_neighbours(xyz, mask, self.kernel, self.k, self.max_dist, self.wrap_columns, self.backend)

    def forward(self, x: Tensor, xyz: Tensor, mask: Tensor, idx: Tensor | None = None) -> Tensor:
        if idx is None:
            idx = self.neighbours(xyz, mask)
        nb = idx >= 0  # (B, h, w, K)
        p = zero_invalid(xyz, mask)
        x = zero_invalid(x, mask)
        q = self.phi(x)
        flat = lambda t: rearrange(t, "b h w c -> b (h w) c")  # noqa: E731
        key = gather_points(flat(self.psi(x)), idx)  # (B, h, w, K, C)
        val = gather_points(flat(self.alpha(x)), idx)
        delta = self.theta(p.unsqueeze(-2) - gather_points(flat(p), idx))  # theta(p_i - p_j)
        logits = self.gamma(q.unsqueeze(-2) - key + delta)  # (B, h, w, K, C / s)
        # masked softmax over the neighbours (finite fill: rows without neighbours stay finite)
        logits = logits.masked_fill(~nb.unsqueeze(-1), torch.finfo(logits.dtype).min)
        attn = torch.softmax(logits, dim=-2) * nb.unsqueeze(-1).to(logits.dtype)
        v = rearrange(val + delta, "... k (s c) -> ... k s c", s=self.share_channels)
        out = (v * attn.unsqueeze(-2)).sum(dim=-3)  # (B, h, w, s, C / s)
        return zero_invalid(rearrange(out, "... s c -> ... (s c)"), mask)


class PointTransformerBlock(nn.Module):
    """Residual Point Transformer block (Zhao et al. 2021, Fig. 4b).

    ``y = act(norm1(Linear(x)))``; ``y = act(norm2(PointTransformerLayer(y)))``;
    ``out = act(x + norm3(Linear(y)))`` (the authors' code, LayerNorm for BatchNorm),
    zero at invalid pixels.

    Args:
        dim: channels ``C``; the other arguments go to :class:`PointTransformerLayer`.
        norm_layer: ``norm_layer(C)`` per point (``None``: none). Default ``nn.LayerNorm``.

    Forward: ``x (B, h, w, C)``, ``xyz (B, h, w, 3)``, ``mask (B, h, w)``,
    ``idx (B, h, w, k) | None`` -> ``(B, h, w, C)``.
    """

    def __init__(
        self,
        dim: int,
        kernel: Size2 = (5, 9),
        k: int = 16,
        max_dist: float | None = None,
        share_channels: int = 8,
        pos_hidden: int = 3,
        norm_layer: Callable[[int], nn.Module] | None = nn.LayerNorm,
        wrap_columns: bool = True,
        backend: str | None = None,
    ) -> None:
        super().__init__()
        bias = norm_layer is None
        norm = (lambda: norm_layer(dim)) if norm_layer is not None else nn.Identity
        self.linear1 = nn.Linear(dim, dim, bias=bias)
        self.norm1 = norm()
        self.attn = PointTransformerLayer(dim, kernel, k, max_dist, share_channels, pos_hidden, norm_layer,
                                          wrap_columns, backend)
        self.norm2 = norm()
        self.linear3 = nn.Linear(dim, dim, bias=bias)
        self.norm3 = norm()
        self.act = nn.ReLU()

    def forward(self, x: Tensor, xyz: Tensor, mask: Tensor, idx: Tensor | None = None) -> Tensor:
        x = zero_invalid(x, mask)
        y = self.act(self.norm1(self.linear1(x)))
        y = self.act(self.norm2(self.attn(y, xyz, mask, idx)))
        y = self.norm3(self.linear3(y))
        return zero_invalid(self.act(x + y), mask)


class PointTransformerBackbone(Backbone):
    """Point Transformer backbone (RegFormer++ Table 10 (d)).

    Level ``l``: transition down (:class:`SetAbstraction`, stride ``level_strides[l]``:
    4 x 8 from the input, then 2 x 2, 2 x 2, 1 x 2; kNN with ``down_k`` in the
    ``down_kernels`` window of the finer image; MLP ``(*down_hidden[l], channels[l])``:
    8-8-16 on the raw points at level 0, a single Linear + norm + ReLU after, as Zhao
    et al.), then ``depths[l]`` :class:`PointTransformerBlock` (vector attention over
    the ``attn_k`` nearest points of the ``attn_kernels`` window of the level image; the
    neighbourhood is computed once per level). For 64 x 1792: 16 x 224 x 16,
    8 x 112 x 32, 4 x 56 x 64, 4 x 28 x 64. The paper gives no hyper-parameters for this
    ablation; these are ours and Zhao et al.'s (docs/backbones.md).

    Level points / masks: first valid pixel of each block, valid if any
    (:func:`~lidarreg.backbones.set_abstraction.block_first_valid`); features zero at
    invalid pixels; invalid input pixels never influence valid outputs.

    Args:
        channels: width of each level (default ``(16, 32, 64, 64)``; each divisible by
            ``share_channels``).
        depths: Point Transformer blocks per level (default 2 each).
        level_strides: stride of each level w.r.t. the previous one (level 0: the input).
        down_kernels, down_k, down_radii: window, neighbours and radius (``None``: kNN)
            of each transition down.
        down_hidden: hidden widths of each transition-down MLP.
        attn_kernels, attn_k, attn_radius: the attention neighbourhoods.
        share_channels, pos_hidden: of every :class:`PointTransformerLayer`.
        norm_layer: per-point norm (``None``: none). Default ``nn.LayerNorm``.
        wrap_columns: neighbourhoods wrap around the azimuth seam.
        backend: ``lidarreg_ops`` backend.

    Forward: ``xyz (B, H, W, 3)``, ``mask (B, H, W)`` bool, ``row_elevation (B, H) | None``
    -> four :class:`~lidarreg.layers.pyramid.PyramidLevel`, finest first.
    """

    def __init__(
        self,
        channels: Sequence[int] = (16, 32, 64, 64),
        depths: Sequence[int] = (2, 2, 2, 2),
        level_strides: Sequence[Size2] = LEVEL_STRIDES,
        down_kernels: Sequence[Size2] = ((9, 15), (5, 9), (5, 9), (5, 9)),
        down_k: Sequence[int] = (16, 16, 16, 16),
        down_radii: Sequence[float | None] = (None, None, None, None),
        down_hidden: Sequence[Sequence[int]] = ((8, 8), (), (), ()),
        attn_kernels: Sequence[Size2] = ((5, 9), (5, 9), (5, 9), (5, 9)),
        attn_k: Sequence[int] = (16, 16, 16, 16),
        attn_radius: float | None = None,
        share_channels: int = 8,
        pos_hidden: int = 3,
        norm_layer: Callable[[int], nn.Module] | None = nn.LayerNorm,
        wrap_columns: bool = True,
        backend: str | None = None,
    ) -> None:
        super().__init__()
        self.channels = tuple(int(c) for c in channels)
        n = len(self.channels)
        if n < 1 or any(c < 1 for c in self.channels):
            raise ValueError(f"channels must be positive widths, got {channels!r}")
        depths = [int(d) for d in check_per_level("depths", depths, n)]
        if any(d < 0 for d in depths):
            raise ValueError(f"depths must be non-negative, got {depths}")
        self.strides = cumulative_strides(check_per_level("level_strides", level_strides, n))
        down_kernels = check_per_level("down_kernels", down_kernels, n)
        down_k = check_per_level("down_k", down_k, n)
        down_radii = check_per_level("down_radii", down_radii, n)
        down_hidden = check_per_level("down_hidden", down_hidden, n)
        attn_kernels = check_per_level("attn_kernels", attn_kernels, n)
        attn_k = check_per_level("attn_k", attn_k, n)
        self.downs = nn.ModuleList()
        self.stages = nn.ModuleList()
        c_in = 0
        for i in range(n):
            self.downs.append(SetAbstraction(
                c_in, (*down_hidden[i], self.channels[i]), stride=level_strides[i], kernel=down_kernels[i],
                k=down_k[i], max_dist=down_radii[i], norm_layer=norm_layer, wrap_columns=wrap_columns,
                backend=backend))
            self.stages.append(nn.ModuleList(
                PointTransformerBlock(self.channels[i], attn_kernels[i], attn_k[i], attn_radius, share_channels,
                                      pos_hidden, norm_layer, wrap_columns, backend)
                for _ in range(depths[i])))
            c_in = self.channels[i]

    def forward(self, xyz: Tensor, mask: Tensor, row_elevation: Tensor | None = None) -> list[PyramidLevel]:
        """``xyz (B,H,W,3)``, ``mask (B,H,W)`` -> four :class:`PyramidLevel`, finest first."""
        check_backbone_inputs(xyz, mask, row_elevation)
        feat, pts, valid = None, xyz, mask
        xyzs, feats, masks = [], [], []
        for down, blocks in zip(self.downs, self.stages):
            feat, pts, valid = down(pts, valid, feat)
            if len(blocks):
                idx = blocks[0].attn.neighbours(pts, valid)
                for blk in blocks:
                    feat = blk(feat, pts, valid, idx)
            xyzs.append(pts)
            feats.append(feat)
            masks.append(valid)
        return self.levels(xyzs, feats, masks, row_elevation)
