"""Projection masks and window-attention masks for range-image transformers.

RegFormer++ (Sec. 3.4, "Point Swin Transformer", paragraph "Projection Masks")
projects a LiDAR scan to an ``H x W`` pseudo image whose pixels hold the raw
``x, y, z`` of a point; pixels that received no point are exactly ``(0, 0, 0)``.
The projection mask (Eq. 3) is

    M = -inf  where x = y = z = 0   (invalid / empty pixel)
    M = 0     otherwise             (valid pixel)

and is added to the attention logits of every window attention (Eq. 5)::

    Head_h = softmax(Q K^T / sqrt(d) + M + Bias) V

so that empty pixels get zero attention weight. It is downsampled together with
the features at each stage.

This module supplies

* :func:`mask_from_xyz` -- validity mask ``(B, H, W)`` bool from the pseudo image;
* :func:`downsample_mask` -- ``"any"`` (patch merging) or ``"stride"`` (the paper's
  stride-based sampling) downsampling;
* :func:`window_partition` / :func:`window_reverse` -- Swin window reshapes;
* :class:`ProjectionMask` -- the additive mask of Eq. 3 and SDPA-ready window
  attention masks for regular and shifted windows, for self- and cross-attention.

Conventions
-----------
* A validity mask is a ``torch.bool`` tensor of shape ``(B, H, W)``, ``True`` = a
  point was projected there.
* Windows are ordered batch-major, then window row, then window column
  (``index = b * nW + i * (W // ww) + j``); tokens inside a window are row-major
  (``N = wh * ww``). This matches Swin and :func:`window_partition`.
* Attention masks mask **keys** (columns of the ``N x N`` logits), never queries.
  Every query row keeps at least one allowed key, so attention outputs are always
  finite. Where a query has no valid key it is allowed to attend to *all* keys it
  could attend to without the projection mask (uniform attention over its window /
  shifted-window region); such outputs are finite but meaningless.
* Shifted windows follow Swin: features are rolled by ``-shift`` before
  partitioning (:meth:`ProjectionMask.cyclic_shift`) and rolled back after
  (``inverse=True``). Columns of a range image wrap around 360 degrees of azimuth,
  so with ``wrap_columns=True`` the roll in W needs no region mask; rows never wrap,
  so tokens from different row regions are kept apart as in Swin.

Differences from the public RegFormer code (deliberate): that code applied the mask
only in shifted windows and with shape ``(B*nW, 1, N, 1)``, i.e. it blanked query
rows; here keys are masked in every window, regular and shifted.
"""

from __future__ import annotations

from typing import Literal

import torch
from einops import rearrange
from torch import Tensor, nn

from .checks import Size2, check_mask, to_pair

__all__ = [
    "ProjectionMask",
    "downsample_mask",
    "mask_from_xyz",
    "window_partition",
    "window_reverse",
]

DownsampleMode = Literal["any", "stride"]


# --------------------------------------------------------------------------- #
# validation helpers
# --------------------------------------------------------------------------- #
def _check_divisible(h: int, w: int, window: tuple[int, int], name: str, shape: tuple[int, ...]) -> None:
    if h % window[0] or w % window[1]:
        raise ValueError(
            f"{name} of shape {shape} has (H, W) = ({h}, {w}), which is not divisible by "
            f"window_size {window}; pad or crop the image to a multiple of the window size"
        )


# --------------------------------------------------------------------------- #
# free functions
# --------------------------------------------------------------------------- #
def mask_from_xyz(xyz: Tensor) -> Tensor:
    """Validity mask of a projected pseudo image.

    Args:
        xyz: ``(B, H, W, 3)`` floating tensor of raw point coordinates; empty
            pixels are exactly ``(0, 0, 0)``.

    Returns:
        ``(B, H, W)`` ``torch.bool``: ``True`` where any coordinate is non-zero and
        all coordinates are finite. A pixel containing NaN (or +-inf) is invalid.
    """
    if not isinstance(xyz, Tensor):
        raise TypeError(f"xyz must be a torch.Tensor of shape (B, H, W, 3), got {type(xyz).__name__}")
    if xyz.ndim != 4 or xyz.shape[-1] != 3:
        raise ValueError(f"xyz must have shape (B, H, W, 3), got shape {tuple(xyz.shape)}")
    if not xyz.is_floating_point():
        raise TypeError(f"xyz must be a floating tensor of shape (B, H, W, 3), got dtype {xyz.dtype}")
    return (xyz != 0).any(dim=-1) & torch.isfinite(xyz).all(dim=-1)


def downsample_mask(mask: Tensor, stride: Size2, mode: DownsampleMode = "any") -> Tensor:
    """Downsample a validity mask by ``stride``.

    Args:
        mask: ``(B, H, W)`` ``torch.bool``.
        stride: int or ``(sh, sw)``.
        mode: ``"any"`` -- an output pixel is valid if any pixel of its
            ``sh x sw`` input block is valid (what 2x2 patch merging needs, since
            the merged token carries features of every pixel in the block);
            ``"stride"`` -- the output pixel copies the top-left pixel of its block
            (the paper's stride-based sampling of kernel centres, Sec. 3.3/3.4).

    Returns:
        ``(B, ceil(H / sh), ceil(W / sw))`` ``torch.bool``. If ``H`` or ``W`` is not
        a multiple of the stride, the last block is partial (``"any"`` looks only
        at the pixels that exist; ``"stride"`` still takes its top-left pixel),
        matching ``x[:, ::sh, ::sw]`` and ceil-mode pooling.
    """
    check_mask(mask)
    sh, sw = to_pair(stride, "stride")
    if mode == "stride":
        return mask[:, ::sh, ::sw].clone()
    if mode != "any":
        raise ValueError(f"mode must be 'any' or 'stride', got {mode!r}")
    b, h, w = mask.shape
    pad_h, pad_w = (-h) % sh, (-w) % sw
    if pad_h or pad_w:
        mask = torch.nn.functional.pad(mask, (0, pad_w, 0, pad_h), value=False)
    blocks = rearrange(mask, "b (h sh) (w sw) -> b h w (sh sw)", sh=sh, sw=sw)
    return blocks.any(dim=-1)


def window_partition(x: Tensor, window_size: Size2) -> Tensor:
    """Split an image into non-overlapping windows.

    Args:
        x: ``(B, H, W, C)`` tensor of any dtype (bool masks: use ``mask[..., None]``).
        window_size: int or ``(wh, ww)``; ``H % wh == 0`` and ``W % ww == 0``.

    Returns:
        ``(B * nW, wh * ww, C)`` with ``nW = (H // wh) * (W // ww)``; windows are
        ordered batch, window row, window column; tokens are row-major.
    """
    wh, ww = to_pair(window_size, "window_size")
    if not isinstance(x, Tensor) or x.ndim != 4:
        shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise ValueError(f"x must have shape (B, H, W, C), got {shape}")
    _check_divisible(x.shape[1], x.shape[2], (wh, ww), "x", tuple(x.shape))
    B, H, W, C = x.shape
    nh, nw = H // wh, W // ww
    # b (nh wh) (nw ww) c -> (b nh nw) (wh ww) c
    return x.reshape(B, nh, wh, nw, ww, C).permute(0, 1, 3, 2, 4, 5).reshape(B * nh * nw, wh * ww, C)


def window_reverse(windows: Tensor, window_size: Size2, H: int, W: int) -> Tensor:
    """Inverse of :func:`window_partition`.

    Args:
        windows: ``(B * nW, wh * ww, C)``.
        window_size: int or ``(wh, ww)``.
        H, W: image size, multiples of ``wh`` and ``ww``.

    Returns:
        ``(B, H, W, C)``.
    """
    wh, ww = to_pair(window_size, "window_size")
    if not isinstance(windows, Tensor) or windows.ndim != 3:
        shape = tuple(windows.shape) if isinstance(windows, Tensor) else type(windows).__name__
        raise ValueError(f"windows must have shape (B * nW, wh * ww, C), got {shape}")
    _check_divisible(H, W, (wh, ww), "image", (H, W))
    nh, nw = H // wh, W // ww
    if windows.shape[1] != wh * ww or windows.shape[0] % (nh * nw):
        raise ValueError(
            f"windows of shape {tuple(windows.shape)} do not match window_size {(wh, ww)} "
            f"and image (H, W) = ({H}, {W}): expected (B * nW, wh * ww, C) = (B * {nh * nw}, {wh * ww}, C)"
        )
    B, C = windows.shape[0] // (nh * nw), windows.shape[2]
    # (b nh nw) (wh ww) c -> b (nh wh) (nw ww) c
    return windows.reshape(B, nh, nw, wh, ww, C).permute(0, 1, 3, 2, 4, 5).reshape(B, H, W, C)


# --------------------------------------------------------------------------- #
# ProjectionMask
# --------------------------------------------------------------------------- #
class ProjectionMask(nn.Module):
    """Projection mask of RegFormer++ (Sec. 3.4, Eq. 3) and its window attention masks (Eq. 5).

    Stateless (no parameters, no buffers): the validity mask of each frame is passed
    in at every call, so one instance serves every block of a stage.

    Args:
        window_size: int or ``(wh, ww)``; ``N = wh * ww`` tokens per window.
        shift_size: roll used for shifted windows, int or ``(sh, sw)`` with
            ``0 <= sh < wh``, ``0 <= sw < ww``. Default: half a window,
            ``(wh // 2, ww // 2)``. A block whose image is a single window row may
            pass ``(0, ww // 2)`` to shift only along azimuth.
        wrap_columns: ``True`` (default) when the columns span 360 degrees of
            azimuth: the W roll joins physical neighbours and gets no region mask.
            ``False`` reproduces Swin's region masks in both directions.

    Example (one shifted self-attention; ``x`` is ``(B, H, W, C)``, ``valid`` is
    ``(B, H, W)`` bool; ``to_heads`` / ``from_heads`` are the caller's qkv reshapes)::

        pm = ProjectionMask(window_size=4)
        tokens = window_partition(pm.cyclic_shift(x), 4)           # (B*nW, N, C)
        q, k, v = to_heads(tokens)                                 # (B*nW, heads, N, d)
        attn_mask = pm.window_mask(valid, shift=True, dtype=q.dtype)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        x = pm.cyclic_shift(window_reverse(from_heads(out), 4, H, W), inverse=True)

    For cross-attention (queries from frame S, keys/values from frame T, same
    ``H x W``) use ``pm.window_mask(valid_s, shift, key_mask=valid_t)``.
    """

    def __init__(
        self,
        window_size: Size2 = 4,
        shift_size: Size2 | None = None,
        wrap_columns: bool = True,
    ) -> None:
        super().__init__()
        self.window_size: tuple[int, int] = to_pair(window_size, "window_size")
        wh, ww = self.window_size
        if shift_size is None:
            shift = (wh // 2, ww // 2)
        else:
            shift = to_pair(shift_size, "shift_size", allow_zero=True)
            if shift[0] >= wh or shift[1] >= ww:
                raise ValueError(f"shift_size {shift} must be smaller than window_size {self.window_size}")
        self.shift_size: tuple[int, int] = shift
        self.wrap_columns = bool(wrap_columns)

    def extra_repr(self) -> str:
        return f"window_size={self.window_size}, shift_size={self.shift_size}, wrap_columns={self.wrap_columns}"

    # -- the paper's mask ---------------------------------------------------- #
    @staticmethod
    def additive(mask: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
        """Additive mask of Eq. 3: ``0`` at valid pixels, ``-inf`` at empty ones.

        Args:
            mask: ``(B, H, W)`` ``torch.bool`` validity.
            dtype: floating dtype of the result.

        Returns:
            ``(B, 1, H, W)`` tensor of ``dtype``. Note: an attention over a set of
            keys that are all invalid would give NaN with this raw mask; use
            :meth:`window_mask` for attention, which guards against that.
        """
        check_mask(mask)
        out = torch.zeros(mask.shape, dtype=dtype, device=mask.device)
        return out.masked_fill_(~mask, float("-inf")).unsqueeze(1)

    @staticmethod
    def downsample(mask: Tensor, stride: Size2, mode: DownsampleMode = "any") -> Tensor:
        """Same as :func:`downsample_mask`."""
        return downsample_mask(mask, stride, mode)

    # -- shifting ------------------------------------------------------------ #
    def cyclic_shift(self, x: Tensor, inverse: bool = False) -> Tensor:
        """Roll ``x`` of shape ``(B, H, W, ...)`` by ``-shift_size`` over dims 1, 2
        (``inverse=True`` rolls back by ``+shift_size``); Swin's cyclic shift."""
        sh, sw = self.shift_size
        if inverse:
            return torch.roll(x, shifts=(sh, sw), dims=(1, 2))
        return torch.roll(x, shifts=(-sh, -sw), dims=(1, 2))

    def _has_region_mask(self) -> tuple[bool, bool]:
        """Whether shifted windows need a region restriction along (H, W)."""
        sh, sw = self.shift_size
        return sh > 0, sw > 0 and not self.wrap_columns

    def region_ids(self, H: int, W: int, device: torch.device | str | None = None) -> Tensor:
        """Swin region label of each pixel of the *rolled* image.

        Two tokens of one shifted window may attend to each other iff they have
        the same label. Rows are split into ``[0, H-wh), [H-wh, H-sh), [H-sh, H)``;
        columns likewise when ``wrap_columns=False``, otherwise they form one
        region. Label = ``3 * row_region + col_region``.

        Returns:
            ``(H, W)`` ``torch.long``.
        """
        wh, ww = self.window_size
        sh, sw = self.shift_size
        _check_divisible(H, W, self.window_size, "image", (H, W))
        split_h, split_w = self._has_region_mask()

        def axis_regions(n: int, win: int, shift: int, split: bool) -> Tensor:
            r = torch.zeros(n, dtype=torch.long, device=device)
            if split:
                r[n - win :] = 1
                r[n - shift :] = 2
            return r

        rows = axis_regions(H, wh, sh, split_h)
        cols = axis_regions(W, ww, sw, split_w)
        return rows[:, None] * 3 + cols[None, :]

    # -- window attention masks --------------------------------------------- #
    def window_mask(
        self,
        mask: Tensor,
        shift: bool = False,
        key_mask: Tensor | None = None,
        *,
        dtype: torch.dtype = torch.float32,
    ) -> Tensor:
        """Attention mask for (shifted-)window attention, usable as SDPA ``attn_mask``.

        Queries are never masked, so the mask depends only on the validity of the
        *key* frame: ``mask`` for self-attention, ``key_mask`` (frame T) for
        cross-attention with queries from frame S (``mask``, which then only fixes
        the expected shape). Both must be given in the original (un-rolled) frame;
        the result refers to windows of ``window_partition(self.cyclic_shift(x))``
        when ``shift=True`` and of ``window_partition(x)`` otherwise.

        A query row whose allowed keys contain no valid key (a fully empty window,
        or an empty shifted-window region in cross-attention) falls back to the
        mask without the projection term: uniform attention over its window /
        region. Those outputs are finite but meaningless; discard them with the
        query frame's validity.

        Args:
            mask: ``(B, H, W)`` ``torch.bool`` validity of the query frame (and of
                the keys when ``key_mask`` is None).
            shift: shifted windows (Point SW-MSA) instead of regular ones (W-MSA).
            key_mask: ``(B, H, W)`` ``torch.bool`` validity of the key/value frame
                for cross-attention; same shape as ``mask``.
            dtype: ``torch.bool`` for a boolean mask (``True`` = may attend, SDPA's
                convention) or a floating dtype (must equal the query dtype for
                SDPA) for an additive ``0 / -inf`` mask.

        Returns:
            ``(B * nW, 1, 1, N)`` when only keys are masked (regular windows, or
            shifted windows needing no region mask), otherwise
            ``(B * nW, 1, N, N)``. Broadcastable to ``(B * nW, heads, N, N)``.
        """
        check_mask(mask, "mask")
        if key_mask is not None:
            check_mask(key_mask, "key_mask")
            if key_mask.shape != mask.shape:
                raise ValueError(
                    f"key_mask must have the same shape (B, H, W) as mask (same window layout), "
                    f"got key_mask {tuple(key_mask.shape)} and mask {tuple(mask.shape)}"
                )
        keys = mask if key_mask is None else key_mask
        b, h, w = keys.shape
        _check_divisible(h, w, self.window_size, "mask", tuple(keys.shape))
        if not (dtype == torch.bool or dtype.is_floating_point):
            raise TypeError(f"dtype must be torch.bool or a floating dtype, got {dtype}")

        if shift:
            keys = self.cyclic_shift(keys)
        # (B*nW, N): validity of each key token
        key_valid = window_partition(keys.unsqueeze(-1), self.window_size).squeeze(-1)

        if shift and any(self._has_region_mask()):
            ids = window_partition(self.region_ids(h, w, keys.device)[None, :, :, None], self.window_size)
            ids = ids.squeeze(-1)  # (nW, N)
            region = ids[:, :, None] == ids[:, None, :]  # (nW, Nq, Nk)
            n_win = region.shape[0]
            allowed = region.unsqueeze(0) & key_valid.reshape(b, n_win, 1, -1)  # (B, nW, Nq, Nk)
            fallback = region.unsqueeze(0).expand_as(allowed)
            allowed = torch.where(allowed.any(dim=-1, keepdim=True), allowed, fallback)
            allowed = allowed.reshape(b * n_win, 1, *region.shape[1:])
        else:
            # fully empty window: drop the key mask (uniform attention)
            empty = ~key_valid.any(dim=-1, keepdim=True)
            allowed = (key_valid | empty)[:, None, None, :]

        if dtype == torch.bool:
            return allowed
        out = torch.zeros(allowed.shape, dtype=dtype, device=allowed.device)
        return out.masked_fill_(~allowed, float("-inf"))

    def forward(
        self,
        mask: Tensor,
        shift: bool = False,
        key_mask: Tensor | None = None,
        *,
        dtype: torch.dtype = torch.float32,
    ) -> Tensor:
        """Alias of :meth:`window_mask`."""
        return self.window_mask(mask, shift, key_mask, dtype=dtype)
