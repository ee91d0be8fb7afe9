"""Point Swin Transformer of RegFormer++ (Sec. 3.4, Eq. 3-6).

Window multi-head attention over the channels-last pseudo image with the projection mask
(Eq. 3) on the **keys** of every window, regular (Point W-MSA) and shifted (Point SW-MSA),
Swin's relative position bias (Eq. 5), pre-norm residual blocks with stochastic depth
(Eq. 6), stages of alternating regular / shifted blocks, and 2x2 (or 1x2) patch merging.

The same block does window **cross attention** (queries from one frame, keys / values
from the other, same ``H x W`` layout, Eq. 7) for the Bijective Association Transformer.

Deliberate differences from the public RegFormer code (see ``docs/swin.md``): keys are
masked in every window (not query rows, not only in shifted windows); a level with a
single window row still shifts (along the columns); drop path is timm's ``DropPath``
(stochastic depth), not ``nn.Dropout``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from einops import rearrange
from timm.layers import DropPath, Mlp, trunc_normal_
from torch import Tensor, nn

from .checks import Size2, check_image, check_image_mask, to_pair
from .helpers import zero_invalid
from .masks import ProjectionMask, window_partition, window_reverse

__all__ = [
    "PatchMerging",
    "PointSwinBlock",
    "PointSwinStage",
    "WindowAttention",
    "drop_path_rates",
    "effective_shift",
    "relative_position_index",
]


# --------------------------------------------------------------------------- #
# helpers
# --------------------------------------------------------------------------- #
def _pad_image(x: Tensor, pad_h: int, pad_w: int, value: float | bool = 0) -> Tensor:
    """Pad ``(B, H, W, ...)`` at the bottom / right."""
    if not (pad_h or pad_w):
        return x
    if x.ndim == 3:  # mask
        return F.pad(x, (0, pad_w, 0, pad_h), value=value)
    return F.pad(x, (0, 0, 0, pad_w, 0, pad_h), value=value)


def relative_position_index(window_size: Size2) -> Tensor:
    """Swin's relative position index of a ``wh x ww`` window.

    Returns:
        ``(N, N)`` long, ``N = wh * ww`` (tokens row-major): the row of the bias table
        ``((2 wh - 1) (2 ww - 1), heads)`` for query token ``i`` and key token ``j``,
        ``(dy + wh - 1) * (2 ww - 1) + (dx + ww - 1)`` with ``(dy, dx) = pos_i - pos_j``.
    """
    wh, ww = to_pair(window_size, "window_size")
    coords = torch.stack(torch.meshgrid(torch.arange(wh), torch.arange(ww), indexing="ij")).flatten(1)  # (2, N)
    rel = coords[:, :, None] - coords[:, None, :]  # (2, N, N)
    return (rel[0] + wh - 1) * (2 * ww - 1) + (rel[1] + ww - 1)


def effective_shift(window_size: Size2, H: int, W: int) -> tuple[int, int]:
    """The roll of a shifted block on an ``H x W`` image (already padded to the window).

    Half a window along each axis, except along an axis that holds a single window
    (``H <= wh`` or ``W <= ww``): shifting there would only split the one window into
    disconnected regions (rows never wrap) and bring nothing from a neighbouring window,
    so the shift is 0 along that axis. A 4 x 56 level with window 4 therefore shifts by
    ``(0, 2)``: along the azimuth only, where the columns wrap around 360 degrees. (The
    reference code's ``<=`` test made such a level never shift at all.)
    """
    wh, ww = to_pair(window_size, "window_size")
    return (wh // 2 if H > wh else 0, ww // 2 if W > ww else 0)


# --------------------------------------------------------------------------- #
# attention
# --------------------------------------------------------------------------- #
class WindowAttention(nn.Module):
    """Multi-head window attention with relative position bias (Sec. 3.4, Eq. 4-5).

    ``Head_h = softmax(Q K^T / sqrt(d_head) + M + Bias) V`` per window, heads
    concatenated and projected by ``W^O`` (Eq. 4). ``M`` is the additive window mask of
    :class:`~lidarreg.layers.masks.ProjectionMask` (projection mask on the keys, plus Swin's
    region mask in shifted windows), ``Bias`` Swin's learned relative position bias
    (table ``((2 wh - 1)(2 ww - 1), heads)``, trunc-normal init, std 0.02).

    Queries come from ``x``; keys and values from ``context`` (cross attention, Eq. 7)
    or from ``x`` itself (self attention). The projections are ``q = Linear(dim, dim)``
    and ``kv = Linear(dim, 2 dim)`` in both cases (a fused qkv split in two).

    Args:
        dim: channels ``C``; must be divisible by ``num_heads``.
        num_heads: heads ``H``; ``d_head = C / H``.
        window_size: int or ``(wh, ww)``.
        qkv_bias: biases in the q / kv projections.
        attn_drop: dropout on the attention weights (training only).
        proj_drop: dropout after ``W^O``.

    Forward:
        ``x`` ``(B*, N, C)`` query windows (``N = wh * ww``), ``context`` ``(B*, N, C)``
        or ``None``, ``attn_mask`` additive ``(B*, 1, 1 | N, N)`` in the dtype of ``x``
        or ``None``; returns ``(B*, N, C)``.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        window_size: Size2 = 4,
        qkv_bias: bool = True,
        attn_drop: float = 0.0,
        proj_drop: float = 0.0,
    ) -> None:
        super().__init__()
        if not isinstance(dim, int) or dim < 1:
            raise ValueError(f"dim must be a positive int, got {dim!r}")
        if not isinstance(num_heads, int) or num_heads < 1 or dim % num_heads:
            raise ValueError(f"num_heads must be a positive divisor of dim={dim}, got {num_heads!r}")
        self.dim = dim
        self.num_heads = num_heads
        self.window_size = to_pair(window_size, "window_size")
        wh, ww = self.window_size
        self.head_dim = dim // num_heads
        self.scale = self.head_dim**-0.5
        self.relative_position_bias_table = nn.Parameter(torch.zeros((2 * wh - 1) * (2 * ww - 1), num_heads))
        trunc_normal_(self.relative_position_bias_table, std=0.02)
        self.register_buffer("relative_position_index", relative_position_index(self.window_size), persistent=False)
        self.q = nn.Linear(dim, dim, bias=qkv_bias)
        self.kv = nn.Linear(dim, 2 * dim, bias=qkv_bias)
        self.attn_drop = float(attn_drop)
        self.proj = nn.Linear(dim, dim)
        self.proj_drop = nn.Dropout(proj_drop)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, window_size={self.window_size}, num_heads={self.num_heads}"

    def relative_position_bias(self) -> Tensor:
        """``(heads, N, N)`` bias of Eq. 5."""
        n = self.window_size[0] * self.window_size[1]
        bias = self.relative_position_bias_table[self.relative_position_index.reshape(-1)]
        return bias.view(n, n, -1).permute(2, 0, 1)  # (i j) h -> h i j

    def forward(self, x: Tensor, context: Tensor | None = None, attn_mask: Tensor | None = None) -> Tensor:
        n = self.window_size[0] * self.window_size[1]
        if x.ndim != 3 or x.shape[1] != n or x.shape[2] != self.dim:
            raise ValueError(f"x must have shape (B*nW, N, C) = (B*nW, {n}, {self.dim}), got {tuple(x.shape)}")
        kv_in = x if context is None else context
        if kv_in.shape != x.shape:
            raise ValueError(f"context must have the shape of x {tuple(x.shape)}, got {tuple(kv_in.shape)}")
        b, h = x.shape[0], self.num_heads
        # (plain views: einops' per-call overhead was a tenth of a registration on the CPU)
        q = self.q(x).view(b, n, h, -1).transpose(1, 2)  # b n (h d) -> b h n d
        k, v = self.kv(kv_in).view(b, n, 2, h, -1).permute(2, 0, 3, 1, 4).unbind(0)  # -> two b h n d
        bias = self.relative_position_bias().to(q.dtype).unsqueeze(0)  # (1, heads, N, N)
        mask = bias if attn_mask is None else attn_mask + bias
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.attn_drop if self.training else 0.0, scale=self.scale
        )
        out = out.transpose(1, 2).reshape(b, n, -1)  # b h n d -> b n (h d)
        return self.proj_drop(self.proj(out))


# --------------------------------------------------------------------------- #
# block
# --------------------------------------------------------------------------- #
class PointSwinBlock(nn.Module):
    """Point Swin Transformer block: Point (S)W-MSA + MLP (Sec. 3.4, Eq. 4-6).

    ``x = x + DropPath(W-MSA(LN(x)))``; ``x = x + DropPath(MLP(LN(x)))`` (pre-norm, Eq. 6),
    with regular windows (``shift=False``, Point W-MSA) or windows shifted by half a
    window (``shift=True``, Point SW-MSA: Swin's cyclic roll with the region mask of
    :class:`~lidarreg.layers.masks.ProjectionMask`; columns wrap around the azimuth when
    ``wrap_columns``). The projection mask masks the **keys** of every window.

    Cross attention (Eq. 7): with ``context`` given, queries come from ``x`` and keys /
    values from ``context`` (same ``H x W`` layout; keys masked by ``context_mask``).
    Build the block with ``cross=True`` to give the context its own LayerNorm
    (``norm_context``); a block built with ``cross=False`` normalises a context with
    ``norm1``. A valid query whose window (region) holds no valid key gets a zero
    attention update (nothing to attend to), so its output is ``x + MLP`` only.

    Masking: with ``use_mask=True`` (default) invalid pixels are zeroed on input (so
    whatever they hold never reaches a valid pixel) and on output. ``use_mask=False`` is
    the "no mask" ablation (Table 9): every pixel takes part as a key and no output is
    zeroed (padding added for non-multiple sizes stays masked).

    Sizes: ``H`` / ``W`` that are not multiples of the window are padded at the bottom /
    right with invalid pixels and cropped back. Along an axis with a single window the
    shift is 0 (:func:`effective_shift`): a 4 x 56 level with window 4 shifts by (0, 2).

    Args:
        dim: channels ``C``.
        num_heads: attention heads (``dim % num_heads == 0``).
        window_size: int or ``(wh, ww)``. Default 4 (Sec. 4.1).
        shift: shifted windows (Point SW-MSA).
        mlp_ratio: hidden width of the MLP / ``dim`` (Table 1: 4).
        qkv_bias: biases in the q / kv projections.
        proj_drop: dropout after the attention output projection and in the MLP.
        attn_drop: dropout on the attention weights.
        drop_path: stochastic depth rate (timm ``DropPath``, per sample).
        norm_layer: ``norm_layer(dim)``; default ``nn.LayerNorm``.
        act_layer: MLP activation; default ``nn.GELU``.
        wrap_columns: columns span 360 degrees (no region mask along W).
        use_mask: apply the projection mask (``False``: Table 9 ablation).
        cross: own LayerNorm for the context (cross-attention block).

    Forward:
        ``x`` ``(B, H, W, C)``, ``mask`` ``(B, H, W)`` bool (``None``: all valid),
        ``context`` ``(B, H, W, C)`` | ``None``, ``context_mask`` ``(B, H, W)`` bool |
        ``None`` (required with ``context`` when ``use_mask``) -> ``(B, H, W, C)``.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        window_size: Size2 = 4,
        shift: bool = False,
        mlp_ratio: float = 4.0,
        qkv_bias: bool = True,
        proj_drop: float = 0.0,
        attn_drop: float = 0.0,
        drop_path: float = 0.0,
        norm_layer: Callable[[int], nn.Module] = nn.LayerNorm,
        act_layer: type[nn.Module] = nn.GELU,
        wrap_columns: bool = True,
        use_mask: bool = True,
        *,
        cross: bool = False,
    ) -> None:
        super().__init__()
        if mlp_ratio <= 0:
            raise ValueError(f"mlp_ratio must be positive, got {mlp_ratio!r}")
        if not 0.0 <= float(drop_path) < 1.0:
            raise ValueError(f"drop_path must be in [0, 1), got {drop_path!r}")
        self.dim = dim
        self.num_heads = num_heads
        self.window_size = to_pair(window_size, "window_size")
        self.shift = bool(shift)
        self.wrap_columns = bool(wrap_columns)
        self.use_mask = bool(use_mask)
        self.cross = bool(cross)
        self.norm1 = norm_layer(dim)
        self.norm_context = norm_layer(dim) if cross else None
        self.attn = WindowAttention(dim, num_heads, self.window_size, qkv_bias, attn_drop, proj_drop)
        self.drop_path = DropPath(drop_path) if drop_path > 0 else nn.Identity()
        self.norm2 = norm_layer(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), act_layer=act_layer, drop=proj_drop)
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            trunc_normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)

    def extra_repr(self) -> str:
        return (
            f"dim={self.dim}, num_heads={self.num_heads}, window_size={self.window_size}, shift={self.shift}, "
            f"cross={self.cross}, use_mask={self.use_mask}, wrap_columns={self.wrap_columns}"
        )

    def shift_size(self, H: int, W: int) -> tuple[int, int]:
        """Roll used on an ``H x W`` input (``(0, 0)`` for a regular block)."""
        if not self.shift:
            return (0, 0)
        wh, ww = self.window_size
        return effective_shift(self.window_size, H + (-H) % wh, W + (-W) % ww)

    def forward(
        self,
        x: Tensor,
        mask: Tensor | None,
        context: Tensor | None = None,
        context_mask: Tensor | None = None,
    ) -> Tensor:
        """Window attention (self, or cross to ``context``) and the MLP, both residual.

        Args:
            x: ``(B, H, W, C)`` features, ``C = dim``.
            mask: ``(B, H, W)`` bool, True at valid pixels (None: all valid); with
                ``use_mask`` invalid pixels are zeroed on input and output and never attended to.
            context: ``(B, H, W, C)`` features of the other frame for cross attention
                (keys and values), or None (self attention).
            context_mask: ``(B, H, W)`` bool mask of ``context`` (required with it when
                ``use_mask``).

        Returns:
            ``(B, H, W, C)``.
        """
        check_image(x, "x", self.dim)
        B, H, W, C = x.shape
        given_mask = mask is not None
        mask = check_image_mask(mask, "mask", x)
        if context is not None:
            check_image(context, "context", self.dim)
            if context.shape != x.shape:
                raise ValueError(
                    f"context must have the shape of x (B, H, W, C) = {tuple(x.shape)}, got {tuple(context.shape)}"
                )
            if context_mask is None and self.use_mask and given_mask:
                raise ValueError("context_mask of shape (B, H, W) is required with context (use_mask=True)")
            context_mask = check_image_mask(context_mask, "context_mask", context)
        elif context_mask is not None:
            raise ValueError("context_mask was given without context")

        if self.use_mask:
            x = zero_invalid(x, mask)
            if context is not None:
                context = zero_invalid(context, context_mask)
            key_mask = mask if context is None else context_mask
        else:
            key_mask = torch.ones_like(mask)

        # ---- attention branch ------------------------------------------------ #
        wh, ww = self.window_size
        pad_h, pad_w = (-H) % wh, (-W) % ww
        Hp, Wp = H + pad_h, W + pad_w
        shift = self.shift_size(H, W)
        pm = ProjectionMask(self.window_size, shift_size=shift, wrap_columns=self.wrap_columns)
        do_shift = shift != (0, 0)

        q_in = self.norm1(x)
        if context is None:
            kv_in = None
        else:
            norm = self.norm_context if self.norm_context is not None else self.norm1
            kv_in = norm(context)
        q_in = _pad_image(q_in, pad_h, pad_w)
        keys = _pad_image(key_mask, pad_h, pad_w, value=False)
        queries = _pad_image(mask, pad_h, pad_w, value=False)
        if kv_in is not None:
            kv_in = _pad_image(kv_in, pad_h, pad_w)
        if do_shift:
            q_in = pm.cyclic_shift(q_in)
            kv_in = None if kv_in is None else pm.cyclic_shift(kv_in)

        q_win = window_partition(q_in, self.window_size)
        kv_win = None if kv_in is None else window_partition(kv_in, self.window_size)
        allowed = pm.window_mask(queries, do_shift, key_mask=keys, dtype=torch.bool)  # (B*nW, 1, 1|N, N)
        attn_mask = torch.zeros(allowed.shape, dtype=q_win.dtype, device=q_win.device)
        attn_mask = attn_mask.masked_fill_(~allowed, float("-inf"))
        out = self.attn(q_win, kv_win, attn_mask)  # (B*nW, N, C)
        if context is not None:
            # a query whose window (region) has no valid key attends to nothing
            key_win = window_partition((pm.cyclic_shift(keys) if do_shift else keys).unsqueeze(-1), self.window_size)
            has_key = (allowed & key_win.squeeze(-1)[:, None, None, :]).any(dim=-1)  # (B*nW, 1, 1|N)
            has_key = has_key.reshape(has_key.shape[0], -1, 1)
            out = out * has_key.to(out.dtype)
        out = window_reverse(out, self.window_size, Hp, Wp)
        if do_shift:
            out = pm.cyclic_shift(out, inverse=True)
        out = out[:, :H, :W]

        x = x + self.drop_path(out)
        x = x + self.drop_path(self.mlp(self.norm2(x)))
        if self.use_mask:
            x = zero_invalid(x, mask)
        return x


# --------------------------------------------------------------------------- #
# stage
# --------------------------------------------------------------------------- #
def drop_path_rates(drop_path: float | Sequence[float], depth: int) -> list[float]:
    """Per-block stochastic-depth rates: one float for every block, or one per block."""
    if isinstance(drop_path, (int, float)):
        return [float(drop_path)] * depth
    rates = [float(r) for r in drop_path]
    if len(rates) != depth:
        raise ValueError(f"drop_path must be a float or a sequence of depth={depth} rates, got {len(rates)}")
    return rates


class PointSwinStage(nn.Module):
    """One stage of the Point Swin Transformer (Sec. 3.4, Eq. 6; Table 1).

    ``depth`` :class:`PointSwinBlock` s alternating regular (even index) and shifted
    (odd index) windows. Table 1: stage 1 = ``(16, depth 2, 2 heads)``, stage 2 =
    ``(32, 2, 4)``, stage 3 = ``(64, 6, 8)``, MLP ratio 4, dropout 0.1. We read the
    table's "Dropout 0.1" as the stochastic-depth rate: the reference code's
    ``drop_path`` (built as ``nn.Dropout``, a defect we do not reproduce) carries it,
    so ``drop_path`` defaults to 0.1 here (timm ``DropPath``); ``proj_drop`` /
    ``attn_drop`` default to 0.

    Args:
        dim, depth, num_heads, window_size, mlp_ratio: as above.
        drop_path: a float (every block) or a sequence of ``depth`` rates (e.g. a
            network-wide linear decay computed by the caller).
        qkv_bias, proj_drop, attn_drop, norm_layer, act_layer, wrap_columns, use_mask:
            passed to every block.

    Forward: ``x`` ``(B, H, W, C)``, ``mask`` ``(B, H, W)`` bool -> ``(B, H, W, C)``.
    """

    def __init__(
        self,
        dim: int,
        depth: int,
        num_heads: int,
        window_size: Size2 = 4,
        mlp_ratio: float = 4.0,
        drop_path: float | Sequence[float] = 0.1,
        qkv_bias: bool = True,
        proj_drop: float = 0.0,
        attn_drop: float = 0.0,
        norm_layer: Callable[[int], nn.Module] = nn.LayerNorm,
        act_layer: type[nn.Module] = nn.GELU,
        wrap_columns: bool = True,
        use_mask: bool = True,
    ) -> None:
        super().__init__()
        if not isinstance(depth, int) or depth < 1:
            raise ValueError(f"depth must be a positive int, got {depth!r}")
        rates = drop_path_rates(drop_path, depth)
        self.dim = dim
        self.depth = depth
        self.blocks = nn.ModuleList(
            PointSwinBlock(
                dim,
                num_heads,
                window_size,
                shift=i % 2 == 1,
                mlp_ratio=mlp_ratio,
                qkv_bias=qkv_bias,
                proj_drop=proj_drop,
                attn_drop=attn_drop,
                drop_path=rates[i],
                norm_layer=norm_layer,
                act_layer=act_layer,
                wrap_columns=wrap_columns,
                use_mask=use_mask,
            )
            for i in range(depth)
        )

    def forward(self, x: Tensor, mask: Tensor | None) -> Tensor:
        for blk in self.blocks:
            x = blk(x, mask)
        return x


# --------------------------------------------------------------------------- #
# patch merging
# --------------------------------------------------------------------------- #
class PatchMerging(nn.Module):
    """Patch merging between stages (Sec. 3.1 / 3.4, Fig. 2).

    Concatenates the ``sh x sw`` pixels of each stride block (row-major, ``sh * sw * C``
    channels; invalid pixels contribute zeros), normalises and projects to ``out_dim``
    (``Linear`` without bias, as Swin). The merged pixel is valid if **any** of its
    block is (the merged token carries every pixel's features), and its xyz is the
    xyz of the block's first valid pixel in row-major order (a real point), zero if
    none. Outputs are zero at invalid merged pixels. ``H`` / ``W`` not multiples of the
    stride are padded with invalid pixels (output ``ceil(H / sh) x ceil(W / sw)``).

    Args:
        dim: input channels ``C``.
        out_dim: output channels; default ``2 * dim`` (channels double per stage).
        stride: ``(sh, sw)`` or int; default ``(2, 2)``; ``(1, 2)`` merges only along
            the columns (e.g. 4 x 56 -> 4 x 28).
        norm_layer: ``norm_layer(sh * sw * dim)``; default ``nn.LayerNorm``.

    Forward: ``x`` ``(B, H, W, C)``, ``mask`` ``(B, H, W)`` bool (``None``: all valid),
    ``xyz`` ``(B, H, W, 3)`` | ``None`` -> ``(x (B, h, w, out_dim), mask (B, h, w),
    xyz (B, h, w, 3) | None)``.
    """

    def __init__(
        self,
        dim: int,
        out_dim: int | None = None,
        stride: Size2 = (2, 2),
        norm_layer: Callable[[int], nn.Module] = nn.LayerNorm,
    ) -> None:
        super().__init__()
        self.dim = dim
        self.out_dim = 2 * dim if out_dim is None else int(out_dim)
        self.stride = to_pair(stride, "stride")
        sh, sw = self.stride
        self.norm = norm_layer(sh * sw * dim)
        self.reduction = nn.Linear(sh * sw * dim, self.out_dim, bias=False)
        trunc_normal_(self.reduction.weight, std=0.02)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, out_dim={self.out_dim}, stride={self.stride}"

    def forward(
        self, x: Tensor, mask: Tensor | None, xyz: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        check_image(x, "x", self.dim)
        mask = check_image_mask(mask, "mask", x)
        B, H, W, _ = x.shape
        if xyz is not None:
            check_image(xyz, "xyz", 3)
            if xyz.shape[:3] != x.shape[:3]:
                raise ValueError(f"xyz must have shape (B, H, W, 3) = {(B, H, W, 3)}, got {tuple(xyz.shape)}")
        sh, sw = self.stride
        pad_h, pad_w = (-H) % sh, (-W) % sw
        m = _pad_image(mask, pad_h, pad_w, value=False)
        x = _pad_image(zero_invalid(x, mask), pad_h, pad_w)
        blocks = rearrange(m, "b (h sh) (w sw) -> b h w (sh sw)", sh=sh, sw=sw)
        merged_mask = blocks.any(dim=-1)
        x = rearrange(x, "b (h sh) (w sw) c -> b h w (sh sw c)", sh=sh, sw=sw)
        x = zero_invalid(self.reduction(self.norm(x)), merged_mask)

        merged_xyz = None
        if xyz is not None:
            p = rearrange(_pad_image(xyz, pad_h, pad_w), "b (h sh) (w sw) c -> b h w (sh sw) c", sh=sh, sw=sw)
            first = blocks.to(torch.uint8).argmax(dim=-1)  # first valid pixel (row-major); 0 if none
            merged_xyz = torch.gather(p, 3, first[..., None, None].expand(*first.shape, 1, 3)).squeeze(3)
            merged_xyz = zero_invalid(merged_xyz, merged_mask)
        return x, merged_mask, merged_xyz
