"""The feature pyramid container the backbones produce and the refiner consumes.

A pyramid is a list of :class:`PyramidLevel`, finest level first; every level is a
channels-last image of points and features with its validity mask (docs/conventions.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .checks import check_tensor

__all__ = ["PyramidLevel"]


@dataclass
class PyramidLevel:
    """One level of a feature pyramid, as the refiner takes it.

    Attributes:
        xyz: (B, h, w, 3) point coordinates (the level's own frame); ignored where invalid.
        feat: (B, h, w, C) features; ignored where invalid.
        mask: (B, h, w) bool, True at valid pixels.
        row_elevation: (B, h) elevation of each row in degrees, or None. Needed on
            *target* levels to re-project warped points (:func:`lidarreg.reproject`); for a
            level sampled every ``s`` rows of a :class:`lidarreg.RangeImage` pass
            ``image.row_elevation[:, ::s]``. Without it the refiner estimates it from the
            level's points (:func:`lidarreg.layers.refinement.estimate_row_elevation`).

    Raises:
        TypeError: at construction, for wrong types.
        ValueError: at construction, for wrong shapes.
    """

    xyz: Tensor
    feat: Tensor
    mask: Tensor
    row_elevation: Tensor | None = None

    def __post_init__(self) -> None:
        check_tensor(self.xyz, "PyramidLevel.xyz", "(B, h, w, 3)", ndim=4, last=3)
        if not self.xyz.is_floating_point():
            raise TypeError(f"PyramidLevel.xyz must be floating point, got {self.xyz.dtype}")
        B, h, w, _ = self.xyz.shape
        check_tensor(self.feat, "PyramidLevel.feat", f"({B}, {h}, {w}, C)", ndim=4)
        if self.feat.shape[:3] != (B, h, w):
            raise ValueError(f"PyramidLevel.feat must have shape ({B}, {h}, {w}, C), got {tuple(self.feat.shape)}")
        check_tensor(self.mask, "PyramidLevel.mask", f"({B}, {h}, {w})", ndim=3)
        if self.mask.dtype != torch.bool:
            raise TypeError(f"PyramidLevel.mask must be torch.bool of shape ({B}, {h}, {w}), got {self.mask.dtype}")
        if self.mask.shape != (B, h, w):
            raise ValueError(f"PyramidLevel.mask must have shape ({B}, {h}, {w}), got {tuple(self.mask.shape)}")
        if self.row_elevation is not None:
            check_tensor(self.row_elevation, "PyramidLevel.row_elevation", f"({B}, {h})", ndim=2)
            if self.row_elevation.shape != (B, h):
                raise ValueError(f"PyramidLevel.row_elevation must have shape ({B}, {h}), "
                                 f"got {tuple(self.row_elevation.shape)}")

    @property
    def shape(self) -> tuple[int, int]:
        """(h, w)."""
        return (self.xyz.shape[1], self.xyz.shape[2])

    @property
    def channels(self) -> int:
        """C, the feature channels."""
        return self.feat.shape[-1]

    def to(self, device=None, dtype: torch.dtype | None = None) -> "PyramidLevel":
        """A copy on ``device``; ``dtype`` converts xyz, feat and row_elevation (not the mask)."""
        def mv(x):
            return None if x is None else x.to(device=device, dtype=dtype)

        return PyramidLevel(mv(self.xyz), mv(self.feat), self.mask.to(device=device), mv(self.row_elevation))
