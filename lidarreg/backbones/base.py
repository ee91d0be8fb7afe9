"""The backbone interface: a range image in, a four-level feature pyramid out.

Every backbone of :mod:`lidarreg.backbones` (and any user-written one) follows it, so a
network can swap backbones by name (RegFormer++ Table 10):

* ``forward(xyz (B,H,W,3), mask (B,H,W) bool, row_elevation (B,H) | None) -> list[PyramidLevel]``
  with four levels, finest first: level 0 at stride 4 x 8 (16 x 224 for 64 x 1792),
  level 1 at 8 x 16, level 2 at 16 x 32, level 3 at 16 x 64 (4 x 28);
* ``channels``: the feature width of each level, e.g. ``(16, 32, 64, 64)``;
* ``strides``: the cumulative (row, column) stride of each level w.r.t. the input.

Each level's ``xyz`` holds real points (zeros where invalid), its features are zero at
invalid pixels, and its ``row_elevation`` is the input's, sampled at the level's rows. A
backbone of one's own registers by name with ``@lidarreg.register_backbone``
(:mod:`lidarreg.backbones.registry`); :func:`lidarreg.testing.check_backbone` checks that it
keeps this interface.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from ..layers.checks import check_mask, check_tensor
from ..layers.pyramid import PyramidLevel

__all__ = ["Backbone", "DEFAULT_STRIDES", "check_backbone_inputs", "level_row_elevation"]

#: cumulative strides of levels 0..3 for the RegFormer++ pyramid
DEFAULT_STRIDES: tuple[tuple[int, int], ...] = ((4, 8), (8, 16), (16, 32), (16, 64))


def level_row_elevation(row_elevation: Tensor | None, stride_h: int, height: int) -> Tensor | None:
    """Row elevations of a level whose row ``i`` comes from input rows ``[i*s, (i+1)*s)``.

    The level's points are taken from the first valid pixel of each block (or the
    stride-grid pixel), so the block's first row's elevation is the right estimate for
    most points; the refiner only needs the nearest row.

    Args:
        row_elevation: (B, H) degrees, or None.
        stride_h: cumulative row stride of the level.
        height: rows of the level.

    Returns:
        (B, height) or None.
    """
    if row_elevation is None:
        return None
    out = row_elevation[:, ::stride_h][:, :height]
    if out.shape[1] < height:  # padded levels: repeat the last row
        out = torch.cat([out, out[:, -1:].expand(-1, height - out.shape[1])], 1)
    return out


def check_backbone_inputs(xyz: object, mask: object, row_elevation: object) -> None:
    """Validate the :class:`Backbone` forward arguments: ``xyz`` (B, H, W, 3) floating, ``mask``
    (B, H, W) bool on the same device, ``row_elevation`` (B, H) or None."""
    check_tensor(xyz, "xyz", "(B, H, W, 3)", ndim=4, last=3, floating=True)
    check_mask(mask, "mask")
    if tuple(mask.shape) != tuple(xyz.shape[:3]):
        raise ValueError(f"mask must have shape (B, H, W) = {tuple(xyz.shape[:3])} to match xyz, "
                         f"got {tuple(mask.shape)}")
    if mask.device != xyz.device:
        raise ValueError(f"mask is on {mask.device} but xyz is on {xyz.device}")
    if row_elevation is not None:
        if not isinstance(row_elevation, Tensor):
            raise TypeError("row_elevation must be a torch.Tensor of shape (B, H) or None, "
                            f"got {type(row_elevation).__name__}")
        if tuple(row_elevation.shape) != tuple(xyz.shape[:2]):
            raise ValueError(f"row_elevation must have shape (B, H) = {tuple(xyz.shape[:2])}, "
                             f"got {tuple(row_elevation.shape)}")


class Backbone(nn.Module):
    """Base class of the pyramid backbones (see the module docstring)."""

    channels: tuple[int, ...]
    strides: tuple[tuple[int, int], ...] = DEFAULT_STRIDES

    def levels(self, xyzs: Sequence[Tensor], feats: Sequence[Tensor], masks: Sequence[Tensor],
               row_elevation: Tensor | None) -> list[PyramidLevel]:
        """Package per-level tensors as :class:`PyramidLevel` objects."""
        out = []
        for (sh, _), xyz, feat, mask in zip(self.strides, xyzs, feats, masks):
            out.append(PyramidLevel(xyz=xyz, feat=feat, mask=mask,
                                    row_elevation=level_row_elevation(row_elevation, sh, xyz.shape[1])))
        return out

    def forward(self, xyz: Tensor, mask: Tensor, row_elevation: Tensor | None = None) -> list[PyramidLevel]:
        raise NotImplementedError
