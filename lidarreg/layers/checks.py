"""Input checks shared by the layers: one message style for wrong types, shapes and values.

Every layer validates its arguments when it is built and its inputs when it runs, and
raises ``TypeError`` (wrong type or dtype) or ``ValueError`` (wrong shape or value) with a
message that names the argument and the expected shape, e.g.
``src_feat must have shape (B, n, 64), got shape (2, 10, 32)``. These functions are those
checks; a network composed from the layers can use them for its own arguments.

>>> import torch
>>> from lidarreg.layers.checks import check_tensor, to_pair
>>> check_tensor(torch.zeros(2, 5, 3), "xyz", "(B, n, 3)", ndim=3, last=3).shape
torch.Size([2, 5, 3])
>>> to_pair(4, "window_size")
(4, 4)
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = [
    "Size2",
    "check_cloud_pair",
    "check_distance",
    "check_image",
    "check_image_mask",
    "check_mask",
    "check_per_level",
    "check_positive_int",
    "check_tensor",
    "check_widths",
    "to_pair",
    "valid_mask",
]

#: a size given as ``s`` (meaning ``(s, s)``) or ``(h, w)``
Size2 = int | tuple[int, int]


def check_tensor(x: object, name: str, shape: str, *, ndim: int | None = None, min_ndim: int | None = None,
                 last: int | None = None, last2: tuple[int, int] | None = None, floating: bool = False,
                 dtype: torch.dtype | None = None) -> Tensor:
    """Require a tensor of a given rank / trailing sizes (and a floating or a given dtype).

    Args:
        x: the argument.
        name: its name, for the message.
        shape: the expected shape as written in the message, e.g. ``"(B, H, W, 3)"``.
        ndim: required number of dimensions.
        min_ndim: required minimum number of dimensions.
        last: required size of the last dimension.
        last2: required sizes of the last two dimensions.
        floating: require a floating-point dtype.
        dtype: require exactly this dtype ("like the other inputs").

    Returns:
        ``x``.

    Raises:
        TypeError: not a tensor, not floating, or another dtype.
        ValueError: another shape.
    """
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape {shape}, got {type(x).__name__}")
    if ((ndim is not None and x.ndim != ndim) or (min_ndim is not None and x.ndim < min_ndim)
            or (last is not None and (x.ndim == 0 or x.shape[-1] != last))
            or (last2 is not None and (x.ndim < 2 or tuple(x.shape[-2:]) != tuple(last2)))):
        raise ValueError(f"{name} must have shape {shape}, got shape {tuple(x.shape)}")
    if floating and not x.is_floating_point():
        raise TypeError(f"{name} must be a floating tensor of shape {shape}, got dtype {x.dtype}")
    if dtype is not None and x.dtype != dtype:
        raise TypeError(f"{name} must have dtype {dtype} (like the other inputs), got {x.dtype}")
    return x


def check_image(x: object, name: str, channels: int | None = None) -> Tensor:
    """Require a floating channels-last image ``(B, H, W, C)`` (``C = channels`` if given)."""
    shape = "(B, H, W, C)" if channels is None else f"(B, H, W, {channels})"
    return check_tensor(x, name, shape, ndim=4, last=channels, floating=True)


def check_mask(mask: object, name: str = "mask", shape: Sequence[int] | None = None, *,
               dims: str | None = None) -> Tensor:
    """Require a ``torch.bool`` validity mask.

    Args:
        mask: the argument.
        name: its name, for the message.
        shape: the exact shape it must have (None: only its rank, that of ``dims``).
        dims: the symbolic shape of the message (default ``"(B, H, W)"`` for images,
            ``"(B, n)"`` for a 2-d ``shape``).

    Returns:
        ``mask``.
    """
    if dims is None:
        dims = "(B, n)" if shape is not None and len(shape) == 2 else "(B, H, W)"
    expected = dims if shape is None else f"{dims} = {tuple(shape)}"
    if not isinstance(mask, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor (torch.bool) of shape {expected}, got {type(mask).__name__}")
    if mask.dtype != torch.bool:
        raise TypeError(f"{name} must be a torch.bool validity mask of shape {expected}, got dtype {mask.dtype}"
                        " (use mask_from_xyz(xyz) or `mask != 0`)")
    if shape is None:
        if mask.ndim != dims.count(",") + 1:
            raise ValueError(f"{name} must have shape {dims}, got shape {tuple(mask.shape)}")
    elif tuple(mask.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {expected}, got shape {tuple(mask.shape)}")
    return mask


def valid_mask(mask: Tensor | None, name: str, shape: Sequence[int], device: torch.device | str,
               *, dims: str | None = None) -> Tensor:
    """:func:`check_mask` of a mask that may be ``None`` (every entry valid: an all-True mask)."""
    if mask is None:
        return torch.ones(tuple(shape), dtype=torch.bool, device=device)
    return check_mask(mask, name, shape, dims=dims)


def check_image_mask(mask: Tensor | None, name: str, x: Tensor) -> Tensor:
    """The ``(B, H, W)`` mask of an image ``x`` ``(B, H, W, C)``; ``None`` = every pixel valid."""
    return valid_mask(mask, name, tuple(x.shape[:3]), x.device, dims="(B, H, W)")


def check_per_level(name: str, value: Sequence, n: int) -> list:
    """Require one entry per pyramid level (``n``); returns them as a list."""
    value = list(value)
    if len(value) != n:
        raise ValueError(f"{name} must have one entry per level ({n}), got {len(value)}")
    return value


def check_positive_int(value: object, name: str) -> int:
    """Require an int >= 1 (not a bool)."""
    if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return int(value)


def check_distance(value: object, name: str) -> float | None:
    """Require a positive distance in metres, or ``None`` (no limit)."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise ValueError(f"{name} must be a positive number of metres or None, got {value!r}")
    return float(value)


def check_widths(value: Sequence[int], name: str, *, allow_empty: bool = False) -> tuple[int, ...]:
    """Require MLP widths: a (non-empty unless ``allow_empty``) sequence of positive ints."""
    try:
        widths = tuple(int(v) for v in value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a sequence of positive ints (MLP widths), got {value!r}") from None
    if (not widths and not allow_empty) or any(w < 1 for w in widths):
        kind = "sequence" if allow_empty else "non-empty sequence"
        raise ValueError(f"{name} must be a {kind} of positive ints, got {value!r}")
    return widths


def to_pair(value: Size2, name: str, *, allow_zero: bool = False, odd: bool = False) -> tuple[int, int]:
    """An int or an ``(h, w)`` pair of ints as a tuple of two ints (window, kernel and stride sizes).

    Args:
        value: ``s`` (meaning ``(s, s)``) or ``(h, w)``.
        name: its name, for the message.
        allow_zero: accept 0 (shifts); else the sizes must be positive.
        odd: require odd sizes (kernels centred on a pixel).
    """
    def is_int(v: object) -> bool:
        return isinstance(v, numbers.Integral) and not isinstance(v, bool)

    if is_int(value):
        pair = (int(value), int(value))  # type: ignore[arg-type]
    elif isinstance(value, (tuple, list)) and len(value) == 2 and all(is_int(v) for v in value):
        pair = (int(value[0]), int(value[1]))
    else:
        raise TypeError(f"{name} must be an int or a tuple (h, w) of ints, got {value!r}")
    low = 0 if allow_zero else 1
    if pair[0] < low or pair[1] < low or (odd and (pair[0] % 2 == 0 or pair[1] % 2 == 0)):
        if odd:
            raise ValueError(f"{name} must hold odd positive sizes, got {value!r}")
        bound = "non-negative" if allow_zero else "positive"
        raise ValueError(f"{name} must be {bound}, got {pair}")
    return pair


def check_cloud_pair(src_xyz: object, src_mask: object, tgt_xyz: object, tgt_mask: object) -> None:
    """Require two padded clouds with their masks: xyz (B, N, 3) and (B, M, 3) floating, masks
    (B, N) and (B, M) bool."""
    check_tensor(src_xyz, "src_xyz", "(B, N, 3)", ndim=3, last=3, floating=True)
    check_tensor(tgt_xyz, "tgt_xyz", "(B, M, 3)", ndim=3, last=3, floating=True)
    check_mask(src_mask, "src_mask", src_xyz.shape[:2], dims="(B, N)")
    check_mask(tgt_mask, "tgt_mask", tgt_xyz.shape[:2], dims="(B, M)")
