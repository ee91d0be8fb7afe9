"""Conformance checks for the parts of a network: :func:`check_backbone`.

A backbone of one's own (``@lidarreg.register_backbone``) plugs into every network of the
toolkit when it keeps the interface of :class:`lidarreg.backbones.Backbone`;
:func:`check_backbone` runs the properties the networks rely on and raises
:class:`BackboneCheckError` on the first that fails, with a message that names it::

    import lidarreg
    from lidarreg.testing import check_backbone

    report = check_backbone("my_cnn", sensor="vlp16", width=8)   # or a Backbone module
    print(report.levels)                                          # ((4, 224, 16), ...)

The shipped backbones pass it (``tests/test_backbones.py``); call it from a test of your own.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["CHECKS", "BackboneCheckError", "BackboneReport", "check_backbone"]

#: the properties :func:`check_backbone` checks, in order
CHECKS = ("forward", "levels", "shapes", "masks", "points", "row_elevation", "invalid pixels", "batch", "gradients")


class BackboneCheckError(AssertionError):
    """A backbone that breaks the interface: the message names the backbone and the property."""


@dataclass(frozen=True)
class BackboneReport:
    """What :func:`check_backbone` checked.

    Attributes:
        name: the backbone (its registered name, or its class name).
        image: (batch, H, W) of the images it ran on.
        levels: (rows, columns, channels) of each level, finest first.
        strides: the backbone's ``strides``.
        channels: the backbone's ``channels``.
        checks: the properties that passed (:data:`CHECKS`).
    """

    name: str
    image: tuple[int, int, int]
    levels: tuple[tuple[int, int, int], ...]
    strides: tuple[tuple[int, int], ...]
    channels: tuple[int, ...]
    checks: tuple[str, ...]


def check_backbone(backbone: nn.Module | str, sensor: Any = "vlp16", *, image: Any = None, batch: int = 2,
                   seed: int = 0, atol: float = 1e-5, **settings: Any) -> BackboneReport:
    """Check that a backbone keeps the interface of :class:`lidarreg.backbones.Backbone`.

    The backbone runs on ``batch`` simulated scans of ``sensor`` (a tenth of their valid pixels
    dropped at random, so that invalid pixels lie everywhere), or on the given ``image``, and
    must have, in this order:

    * **forward**: ``forward(xyz (B, H, W, 3), mask (B, H, W), row_elevation (B, H))`` runs;
    * **levels**: it returns four levels (the networks' pyramid), as many as ``strides`` and
      ``channels`` have entries; strides are positive (row, column) pairs that do not shrink;
    * **shapes**: level ``l`` has ``ceil(H / strides[l][0]) x ceil(W / strides[l][1])`` pixels,
      ``xyz (B, h, w, 3)`` and ``feat (B, h, w, channels[l])`` in the input's dtype, a bool
      ``mask (B, h, w)``;
    * **masks**: features and points are exactly zero at invalid level pixels, finite at valid ones;
    * **points**: each valid level point is a valid input point of its stride block;
    * **row_elevation**: each level's is the input's sampled at its rows
      (:func:`lidarreg.backbones.level_row_elevation`);
    * **invalid pixels**: filling the invalid input pixels with huge values or NaN changes no output;
    * **batch**: each cloud's levels are those it gets alone (nothing mixes the clouds of a
      batch: no BatchNorm, no statistics over the batch), in eval mode;
    * **gradients**: in training mode a loss on every level's features gives every parameter a
      finite, non-zero gradient, and the invalid input pixels exactly zero.

    The backbone itself is not changed (a copy runs), nor the global random state.

    Args:
        backbone: a backbone module, or a registered name (built with ``settings``).
        sensor: the sensor preset of the simulated scans (``lidarreg.list_sensors()``).
        image: a :class:`lidarreg.RangeImage` (at least 2 clouds) instead of simulated scans
            (e.g. real scans, or those of another sensor).
        batch: simulated scans (at least 2).
        seed: of the simulated drive, the dropped pixels and the loss weights.
        atol: tolerance of the comparisons of features (points and masks must be equal).
        settings: settings of a backbone given by name.

    Returns:
        A :class:`BackboneReport`.

    Raises:
        BackboneCheckError: the first property that fails (named in the message).
        ValueError, TypeError: an unknown backbone name or settings it does not take; a batch or
            image of fewer than 2 clouds.
    """
    name = backbone if isinstance(backbone, str) else type(backbone).__name__
    if isinstance(backbone, str):
        from .backbones import create_backbone

        backbone = create_backbone(backbone, **settings)
    elif settings:
        raise TypeError(f"settings ({', '.join(settings)}) are for a backbone given by name, not a module")
    if not isinstance(backbone, nn.Module):
        raise TypeError(f"backbone must be an nn.Module or a registered name, got {type(backbone).__name__}")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return _check(copy.deepcopy(backbone), name, _inputs(sensor, image, batch, seed), atol)


# ------------------------------------------------------------------------------------ inputs
def _inputs(sensor: Any, image: Any, batch: int, seed: int) -> tuple[Tensor, Tensor, Tensor]:
    if image is None:
        if batch < 2:
            raise ValueError(f"batch must be at least 2 (the batch check compares clouds), got {batch}")
        from .data.sim import Simulator
        from .layers.projection import RangeProjection

        scans = [s.points for s in Simulator(sensor, seed=seed).scans(batch)]
        image = RangeProjection(sensor)(scans)
    if not all(hasattr(image, f) for f in ("xyz", "mask", "row_elevation")):
        raise TypeError(f"image must be a lidarreg.RangeImage (xyz, mask, row_elevation), got {type(image).__name__}")
    xyz, mask = image.xyz, image.mask
    if xyz.shape[0] < 2:
        raise ValueError(f"the image must hold at least 2 clouds (the batch check compares them), got {xyz.shape[0]}")
    gen = torch.Generator().manual_seed(seed)
    mask = mask & (torch.rand(mask.shape, generator=gen) >= 0.1).to(mask.device)
    xyz = torch.where(mask[..., None], xyz, torch.zeros((), dtype=xyz.dtype, device=xyz.device))
    row_elevation = image.row_elevation
    if row_elevation is None:
        row_elevation = torch.linspace(15.0, -15.0, xyz.shape[1], dtype=xyz.dtype).expand(xyz.shape[0], -1)
    return xyz, mask, row_elevation.to(xyz)


# ---------------------------------------------------------------------------------- the checks
def _check(model: nn.Module, name: str, inputs: tuple[Tensor, Tensor, Tensor], atol: float) -> BackboneReport:
    xyz, mask, row_elevation = inputs
    B, H, W = mask.shape

    def fail(prop: str, msg: str) -> BackboneCheckError:
        return BackboneCheckError(f"backbone {name}: {prop}: {msg} (on a {B} x {H} x {W} image)")

    model.eval()
    # forward
    try:
        with torch.no_grad():
            levels = _run(model, xyz, mask, row_elevation)
    except Exception as exc:  # noqa: BLE001 - reported as the first failing property
        raise fail("forward", f"{type(exc).__name__}: {exc}") from exc
    # levels
    strides, channels = _strides_channels(model, fail)
    if len(levels) != 4 or len(strides) != len(levels) or len(channels) != len(levels):
        raise fail("levels", f"{len(levels)} levels, {len(strides)} strides and {len(channels)} channels; the networks "
                   "take four levels, finest first, with one stride and one width each")
    for l in range(1, len(strides)):
        if strides[l][0] < strides[l - 1][0] or strides[l][1] < strides[l - 1][1]:
            raise fail("levels", f"strides[{l}] = {strides[l]} is finer than strides[{l - 1}] = {strides[l - 1]}")
    # shapes
    for l, (lv, (sh, sw), c) in enumerate(zip(levels, strides, channels)):
        h, w = math.ceil(H / sh), math.ceil(W / sw)
        for field, want in (("xyz", (B, h, w, 3)), ("feat", (B, h, w, c)), ("mask", (B, h, w))):
            got = tuple(getattr(lv, field).shape)
            if got != want:
                raise fail("shapes", f"level {l} {field} is {got}, but strides[{l}] = {(sh, sw)} and channels[{l}] = "
                           f"{c} give {want}")
        if lv.mask.dtype != torch.bool:
            raise fail("shapes", f"level {l} mask is {lv.mask.dtype}, not bool")
        for field in ("xyz", "feat"):
            if getattr(lv, field).dtype != xyz.dtype:
                raise fail("shapes", f"level {l} {field} is {getattr(lv, field).dtype}, the input {xyz.dtype}")
    # masks
    for l, lv in enumerate(levels):
        invalid = ~lv.mask
        for field in ("feat", "xyz"):
            value = getattr(lv, field)
            if bool((value[invalid] != 0).any()):
                raise fail("masks", f"level {l} {field} is not zero at its invalid pixels")
            if not bool(torch.isfinite(value[lv.mask]).all()):
                raise fail("masks", f"level {l} {field} is not finite at valid pixels")
        if not bool(lv.mask.any()):
            raise fail("masks", f"level {l} has no valid pixel")
    # points
    for l, (lv, stride) in enumerate(zip(levels, strides)):
        bad = int(_not_in_block(lv.xyz, lv.mask, xyz, mask, stride).sum())
        if bad:
            raise fail("points", f"{bad} valid points of level {l} are not valid input points of their "
                       f"{stride[0]} x {stride[1]} block (a level's xyz holds real points of the scan)")
    # row_elevation
    from .backbones.base import level_row_elevation

    for l, (lv, (sh, _)) in enumerate(zip(levels, strides)):
        want = level_row_elevation(row_elevation, sh, lv.mask.shape[1])
        got = lv.row_elevation
        if got is None or tuple(got.shape) != tuple(want.shape) or not torch.allclose(got.to(want), want):
            raise fail("row_elevation", f"level {l} row_elevation is "
                       f"{None if got is None else tuple(got.shape)}, not the input's sampled every {sh} rows "
                       "(lidarreg.backbones.level_row_elevation)")
    # invalid pixels
    for fill in (1e4, float("nan")):
        dirty = torch.where(mask[..., None], xyz, torch.full((), fill, dtype=xyz.dtype, device=xyz.device))
        with torch.no_grad():
            other = _run(model, dirty, mask, row_elevation)
        diff = _difference(levels, other, atol)
        if diff:
            raise fail("invalid pixels", f"filling the invalid input pixels with {fill} changes {diff}")
    # batch
    norms = [type(m).__name__ for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    if norms:
        raise fail("batch", f"it has {norms[0]}: in training its statistics mix the clouds of a batch (a pair's "
                   "source and target) and the zeroed invalid pixels; use a per-point norm (nn.LayerNorm)")
    for i in range(B):
        sl = slice(i, i + 1)
        with torch.no_grad():
            alone = _run(model, xyz[sl], mask[sl], row_elevation[sl])
        diff = _difference([_slice(lv, sl) for lv in levels], alone, atol)
        if diff:
            raise fail("batch", f"cloud {i} run alone differs from cloud {i} of the batch: {diff} (something mixes "
                       "the clouds of a batch)")
    # gradients
    model.train()
    model.zero_grad(set_to_none=True)
    x = xyz.clone().requires_grad_(True)
    out = _run(model, x, mask, row_elevation)
    gen = torch.Generator().manual_seed(1)
    loss = sum((lv.feat * torch.randn(lv.feat.shape, generator=gen).to(lv.feat)).sum() for lv in out)
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    zero = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is not None and not bool(p.grad.any())]
    nonfinite = [n for n, p in model.named_parameters()
                 if p.requires_grad and p.grad is not None and not bool(torch.isfinite(p.grad).all())]
    for what, names in (("no gradient reaches", missing), ("the gradient is zero for", zero),
                        ("the gradient is not finite for", nonfinite)):
        if names:
            raise fail("gradients", f"{what} {len(names)} parameter{'s' if len(names) > 1 else ''}: "
                       f"{', '.join(names[:5])}{', ...' if len(names) > 5 else ''} (a loss on every level's features)")
    if x.grad is not None and bool((x.grad[~mask] != 0).any()):
        raise fail("gradients", "the gradient reaches invalid input pixels (their values must not enter the outputs)")
    return BackboneReport(name, (B, H, W), tuple((lv.mask.shape[1], lv.mask.shape[2], lv.feat.shape[-1])
                                                 for lv in levels), strides, channels, CHECKS)


def _run(model: nn.Module, xyz: Tensor, mask: Tensor, row_elevation: Tensor) -> list[Any]:
    levels = model(xyz, mask, row_elevation)
    if not isinstance(levels, Sequence) or not all(
            all(hasattr(lv, f) for f in ("xyz", "feat", "mask", "row_elevation")) for lv in levels):
        raise TypeError(f"forward must return a list of PyramidLevel (xyz, feat, mask, row_elevation), "
                        f"got {type(levels).__name__}")
    return list(levels)


def _strides_channels(model: nn.Module, fail) -> tuple[tuple[tuple[int, int], ...], tuple[int, ...]]:
    try:
        strides = tuple((int(s[0]), int(s[1])) for s in model.strides)
        if any(len(s) != 2 for s in model.strides) or any(min(s) < 1 for s in strides):
            raise ValueError
    except (AttributeError, TypeError, ValueError, IndexError):
        raise fail("levels", f"strides must be positive (row, column) pairs, one per level, got "
                   f"{getattr(model, 'strides', None)!r}") from None
    try:
        channels = tuple(int(c) for c in model.channels)
        if any(c < 1 for c in channels) or any(int(c) != c for c in model.channels):
            raise ValueError
    except (AttributeError, TypeError, ValueError):
        raise fail("levels", f"channels must be positive widths, one per level, got "
                   f"{getattr(model, 'channels', None)!r}") from None
    return strides, channels


def _slice(level: Any, sl: slice) -> Any:
    from .layers.pyramid import PyramidLevel

    re = level.row_elevation[sl] if level.row_elevation is not None else None
    return PyramidLevel(xyz=level.xyz[sl], feat=level.feat[sl], mask=level.mask[sl], row_elevation=re)


def _difference(a: list[Any], b: list[Any], atol: float) -> str:
    """'' when two pyramids agree (masks and points equal, features within ``atol``), else what differs."""
    if len(a) != len(b):
        return f"the number of levels ({len(a)} vs {len(b)})"
    for l, (x, y) in enumerate(zip(a, b)):
        if x.mask.shape != y.mask.shape or not torch.equal(x.mask, y.mask):
            return f"the mask of level {l}"
        if not torch.equal(x.xyz, y.xyz):
            return f"the points of level {l}"
        if not torch.allclose(x.feat, y.feat, atol=atol, rtol=atol):
            err = (x.feat - y.feat).abs().nan_to_num(float("inf")).max().item()
            return f"the features of level {l} (by up to {err:.3g})"
    return ""


def _not_in_block(lv_xyz: Tensor, lv_mask: Tensor, xyz: Tensor, mask: Tensor, stride: tuple[int, int]) -> Tensor:
    """(B, h, w) True where a valid level point is no valid input point of its stride block."""
    B, h, w, _ = lv_xyz.shape
    sh, sw = stride
    H, W = mask.shape[1:]
    ph, pw = h * sh - H, w * sw - W
    X = torch.nn.functional.pad(xyz, (0, 0, 0, pw, 0, ph)).reshape(B, h, sh, w, sw, 3)
    M = torch.nn.functional.pad(mask, (0, pw, 0, ph)).reshape(B, h, sh, w, sw)
    found = ((X == lv_xyz[:, :, None, :, None]).all(-1) & M).any(4).any(2)
    return lv_mask & ~found
