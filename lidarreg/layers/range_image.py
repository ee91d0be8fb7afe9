"""The :class:`RangeImage` container that flows from the projection into the layers."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import torch

from ..sensors import Sensor

__all__ = ["ProjectionStats", "RangeImage"]


@dataclass(frozen=True)
class ProjectionStats:
    """Where the points of one cloud went. The counts add up to ``num_points``.

    Attributes:
        num_points: points given.
        valid_pixels: pixels filled (each holds exactly one point).
        occluded: points that lost their pixel to a nearer point of the same pixel.
        nonfinite: dropped for a NaN or inf coordinate.
        origin: dropped for lying at the origin (0, 0, 0) or within ``min_range``.
        out_of_range: dropped for lying beyond ``max_range``.
        out_of_fov: dropped for lying outside the vertical field of view (elevation rows)
            or on a ring index beyond the image height.
    """

    num_points: int
    valid_pixels: int
    occluded: int
    nonfinite: int
    origin: int
    out_of_range: int
    out_of_fov: int

    @property
    def dropped(self) -> int:
        """Points dropped before the scatter (not counting occluded ones)."""
        return self.nonfinite + self.origin + self.out_of_range + self.out_of_fov

    @property
    def retained_fraction(self) -> float:
        """valid_pixels / num_points (1.0 for an empty cloud)."""
        return self.valid_pixels / self.num_points if self.num_points else 1.0


@dataclass
class RangeImage:
    """A batch of projected scans.

    Attributes:
        xyz: (B, H, W, 3) raw point coordinates, exactly 0 where empty.
        mask: (B, H, W) bool, True where a pixel holds a point.
        index: (B, H, W) int64 index of that point in its input cloud, -1 where empty.
        features: (B, H, W, C) the extra point channels (e.g. intensity), 0 where empty,
            or None when the points had only x, y, z.
        feature_names: names of the C feature channels (may be empty).
        sensor: the sensor model the image was made with.
        row_mode: ``"elevation"`` or ``"ring"``: how rows were assigned.
        stats: one :class:`ProjectionStats` per batch element.
        row_elevation: (B, H) elevation of each row in degrees: the bin centre for
            elevation rows, the median elevation of the row's laser for ring rows (NaN
            for a row without points). Lets layers re-project points without a ring.
    """

    xyz: torch.Tensor
    mask: torch.Tensor
    index: torch.Tensor
    features: torch.Tensor | None
    sensor: Sensor
    row_mode: str
    stats: list[ProjectionStats] = field(default_factory=list)
    feature_names: tuple[str, ...] = ()
    row_elevation: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.xyz.shape[0]

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return (self.xyz.shape[1], self.xyz.shape[2])

    @property
    def device(self) -> torch.device:
        return self.xyz.device

    def to(self, device: torch.device | str) -> "RangeImage":
        """A copy with every tensor moved to ``device``."""
        moved = {
            f.name: (v.to(device) if isinstance(v, torch.Tensor) else v)
            for f in fields(self)
            for v in [getattr(self, f.name)]
        }
        return RangeImage(**moved)

    def valid_points(self, b: int) -> torch.Tensor:
        """(n_b, 3) the points of batch element ``b`` kept in the image, in pixel order."""
        return self.xyz[b][self.mask[b]]
