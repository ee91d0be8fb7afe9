"""Kernel-based efficient patch embedding of RegFormer++ (Sec. 3.3).

The first layer of the feature extraction transformer. Kernel centres sit on a stride
grid of the ``H x W`` pseudo image (row ``4 i``, column ``8 j`` for the default stride:
the paper's "centres predefined according to the stride similar to 2D convolutional
networks"); around each centre the ``9 x 15`` window of the xyz image is searched for
the ``k = 32`` nearest valid points within ``0.75 m`` of the centre point
(:func:`lidarreg_ops.window_select_k`, the "CUDA-based feature gathering" with outlier
filtering), and a shared MLP on the neighbours' coordinates relative to the centre is
max-pooled over the neighbours (PointNet style), giving one 16-channel token per
``4 x 8`` patch. Hyper-parameters are the reference code's (the paper gives only the
output width 16, Sec. 4.1): window 9 x 15, K = 32, 0.75 m, MLP [8, 8, 16].
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from einops import rearrange
from torch import Tensor, nn

from lidarreg_ops import gather_points, neighbour_mlp_max, window_select_k

from .checks import check_mask, check_tensor, to_pair
from .masks import mask_from_xyz
from .helpers import SharedMLP, zero_invalid

__all__ = ["KernelPatchEmbedding"]


class KernelPatchEmbedding(nn.Module):
    """Kernel-based patch embedding (RegFormer++ Sec. 3.3, Fig. 4).

    For every centre ``c = (sh * i, sw * j)`` of the stride grid:

    1. ``idx = window_select_k(xyz, c, xyz[c], kernel, k, max_dist)``: the ``k`` nearest
       valid pixels of the ``kh x kw`` window around ``c`` whose 3D distance to the
       centre point is below ``max_dist`` (the centre itself is always among them);
    2. ``g = MLP(p_idx - p_c [⊕ f_idx])`` for each neighbour (shared MLP: Linear
       [+ norm] + ReLU per layer);
    3. ``feat[i, j] = max`` of ``g`` over the valid neighbours.

    Without a norm layer, steps 2-3 are one fused op (:func:`lidarreg_ops.neighbour_mlp_max`:
    a C++ kernel that evaluates the MLP per neighbour and keeps only the maximum, for the
    forward and for the weights' gradients; the plain-PyTorch reference where the kernel
    cannot run or ``xyz`` needs a gradient).

    A centre is valid iff its pixel is; invalid centres (and valid centres that found no
    neighbour, e.g. a point exactly at the origin) get zero features.

    Args:
        stride: ``(sh, sw)`` (or an int) distance between centres; the output is
            ``(ceil(H / sh), ceil(W / sw))``. Default ``(4, 8)`` (Sec. 4.1: rates 4, 8).
        kernel: odd ``(kh, kw)`` search window. Default ``(9, 15)``.
        k: neighbours per centre. Default 32.
        max_dist: neighbours must lie strictly closer than this (metres) to the centre
            point; ``None`` for no limit. Default 0.75.
        mlp: output widths of the shared MLP layers. Default ``(8, 8, 16)``; the
            output has ``mlp[-1]`` channels.
        in_features: extra per-pixel channels (e.g. intensity) concatenated to the
            relative coordinates; 0 (default) uses geometry only, as the paper.
        norm_layer: optional per-neighbour normalisation after each Linear, built as
            ``norm_layer(width)`` (e.g. ``nn.LayerNorm``). ``None`` (default): no norm.
            Batch statistics (BatchNorm) are deliberately not offered: they would mix
            the padding of empty neighbour slots into every valid feature.
        wrap_columns: columns wrap around 360 degrees of azimuth in the search.
        backend: ``lidarreg_ops`` backend for ``window_select_k`` (``None`` = best).

    Shapes (``h = ceil(H / sh)``, ``w = ceil(W / sw)``, ``C = mlp[-1]``):
        ``forward(xyz (B, H, W, 3), mask (B, H, W) bool | None, features (B, H, W, F) | None)``
        returns ``(feat (B, h, w, C), center_xyz (B, h, w, 3), center_mask (B, h, w))``.

    H or W not a multiple of the stride needs no padding: centres are the existing
    pixels ``(sh * i, sw * j)``, which is exactly what padding the bottom / right with
    invalid pixels would give, except that the column wrap keeps the true seam
    (``W`` columns), as it should for a 360 degree scan.

    The output is differentiable with respect to ``xyz`` (and ``features``): the
    neighbours are gathered by index from ``xyz`` and their offsets recomputed
    (the indices themselves are piecewise constant).
    """

    def __init__(
        self,
        stride: int | tuple[int, int] = (4, 8),
        kernel: int | tuple[int, int] = (9, 15),
        k: int = 32,
        max_dist: float | None = 0.75,
        mlp: Sequence[int] = (8, 8, 16),
        in_features: int = 0,
        norm_layer: Callable[[int], nn.Module] | None = None,
        wrap_columns: bool = True,
        backend: str | None = None,
    ) -> None:
        super().__init__()
        self.stride = to_pair(stride, "stride")
        self.kernel = to_pair(kernel, "kernel")
        if self.kernel[0] % 2 == 0 or self.kernel[1] % 2 == 0:
            raise ValueError(f"kernel sizes must be odd (the window is centred), got {self.kernel}")
        if not isinstance(k, int) or isinstance(k, bool) or k < 1:
            raise ValueError(f"k must be a positive int, got {k!r}")
        if max_dist is not None and not (float(max_dist) >= 0):
            raise ValueError(f"max_dist must be >= 0 or None, got {max_dist!r}")
        widths = tuple(int(c) for c in mlp)
        if not widths or any(c < 1 for c in widths):
            raise ValueError(f"mlp must be a non-empty sequence of positive widths, got {mlp!r}")
        if not isinstance(in_features, int) or in_features < 0:
            raise ValueError(f"in_features must be a non-negative int, got {in_features!r}")
        self.k = k
        self.max_dist = None if max_dist is None else float(max_dist)
        self.in_features = in_features
        self.out_dim = widths[-1]
        self.wrap_columns = bool(wrap_columns)
        self.backend = backend
        #: Linear + ReLU layers only: steps 2-3 run fused (lidarreg_ops.neighbour_mlp_max)
        self.fused = norm_layer is None
        layers: list[nn.Module] = []
        c_in = 3 + in_features
        for c_out in widths:
            layers.append(nn.Linear(c_in, c_out))
            if norm_layer is not None:
                layers.append(norm_layer(c_out))
            layers.append(nn.ReLU(inplace=True))
            c_in = c_out
        # on (n, C) rows, so that the in-place activations act on the products' own outputs
        self.mlp = SharedMLP(*layers)

    def extra_repr(self) -> str:
        return (
            f"stride={self.stride}, kernel={self.kernel}, k={self.k}, max_dist={self.max_dist}, "
            f"in_features={self.in_features}, out_dim={self.out_dim}, wrap_columns={self.wrap_columns}"
        )

    def forward(
        self, xyz: Tensor, mask: Tensor | None = None, features: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Embed the pseudo image (Sec. 3.3).

        Args:
            xyz: ``(B, H, W, 3)`` float32/float64 point coordinates (0 where empty).
            mask: ``(B, H, W)`` bool validity; ``None`` derives it from ``xyz``
                (:func:`~lidarreg.layers.masks.mask_from_xyz`). Pixels outside the mask are
                ignored whatever they hold.
            features: ``(B, H, W, in_features)`` extra channels, required iff
                ``in_features > 0``.

        Returns:
            ``feat`` ``(B, h, w, C)`` (zero at invalid centres), ``center_xyz``
            ``(B, h, w, 3)`` (the centre points, zero where invalid) and
            ``center_mask`` ``(B, h, w)`` bool.
        """
        check_tensor(xyz, "xyz", "(B, H, W, 3)", ndim=4, last=3, floating=True)
        B, H, W, _ = xyz.shape
        if mask is None:
            mask = mask_from_xyz(xyz)
        else:
            check_mask(mask, "mask")
            if mask.shape != (B, H, W):
                raise ValueError(f"mask must have shape (B, H, W) = {(B, H, W)} to match xyz, got {tuple(mask.shape)}")
        if self.in_features > 0:
            if features is None:
                raise ValueError(f"features of shape (B, H, W, {self.in_features}) are required (in_features > 0)")
            check_tensor(features, "features", f"(B, H, W, {self.in_features})", ndim=4, last=self.in_features, floating=True)
            if features.shape[:3] != (B, H, W):
                raise ValueError(
                    f"features must have shape (B, H, W, F) = {(B, H, W, self.in_features)}, got {tuple(features.shape)}"
                )
        elif features is not None:
            raise ValueError("features were given but the layer was built with in_features=0")

        # invalid pixels hold exactly 0 for the search, whatever the caller put there
        ref = zero_invalid(xyz, mask)
        sh, sw = self.stride
        center_mask = mask[:, ::sh, ::sw]
        center_xyz = ref[:, ::sh, ::sw]
        h, w = center_mask.shape[1:]
        rows = torch.arange(0, H, sh, device=xyz.device)
        cols = torch.arange(0, W, sw, device=xyz.device)
        centers = torch.stack(torch.meshgrid(rows, cols, indexing="ij"), dim=-1)
        centers = centers.unsqueeze(0).expand(B, h, w, 2).contiguous()

        idx, _ = window_select_k(
            ref,
            centers,
            center_xyz.contiguous(),
            kernel=self.kernel,
            k=self.k,
            max_dist=self.max_dist,
            wrap=self.wrap_columns,
            backend=self.backend,
        )
        # only valid centres take neighbours
        idx = idx.masked_fill(~center_mask.unsqueeze(-1), -1)  # (B, h, w, k)
        points = rearrange(ref, "b h w c -> b (h w) c")
        if self.in_features > 0:
            feats = zero_invalid(features, mask)
            points = torch.cat([points, rearrange(feats, "b h w c -> b (h w) c").to(ref.dtype)], -1)
        if self.fused:
            # Linear + ReLU layers: the fused op (no (B, h, w, k, C) activations in memory)
            linears = [layer for layer in self.mlp if isinstance(layer, nn.Linear)]
            feat = neighbour_mlp_max(points, center_xyz.reshape(B, h * w, 3), idx.reshape(B, h * w, self.k),
                                     [lin.weight for lin in linears], [lin.bias for lin in linears],
                                     backend="reference" if self.backend == "reference" else None)
            return feat.reshape(B, h, w, -1), center_xyz, center_mask
        nb_valid = idx >= 0
        nb = gather_points(points, idx)  # (B, h, w, k, 3 + F)
        rel = torch.cat([nb[..., :3] - center_xyz.unsqueeze(-2), nb[..., 3:]], dim=-1)
        g = self.mlp(rel)  # (B, h, w, k, C)
        g = g.masked_fill(~nb_valid.unsqueeze(-1), float("-inf"))
        feat = g.amax(dim=-2)
        has_nb = nb_valid.any(dim=-1, keepdim=True)
        feat = torch.where(has_nb, feat, torch.zeros((), dtype=feat.dtype, device=feat.device))
        return feat, center_xyz, center_mask
