"""The metadata record returned by ``read_points(..., with_info=True)``."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["PointFileInfo"]


@dataclass(frozen=True)
class PointFileInfo:
    """What :func:`lidarreg.data.io.read_points` learned about a file.

    Attributes:
        path: the file, as passed (``os.fspath``).
        format: the format family: ``"kitti_bin"``, ``"nuscenes_bin"``, ``"pcd"``,
            ``"ply"``, ``"feather"``, ``"npy"``, ``"npz"``, ``"las"`` or ``"laz"``.
        names: one name per channel of the returned array (length C); always
            starts with ``("x", "y", "z")``.
        num_points_in_file: points stored in the file, before dropping any.
        dropped_nonfinite: points dropped because x, y or z was NaN or infinite;
            the returned array has ``num_points_in_file - dropped_nonfinite`` rows.
        encoding: how the payload is stored, e.g. ``"binary_compressed"`` (PCD),
            ``"binary_big_endian"`` (PLY), ``"ascii"``, ``"binary"``.
    """

    path: str
    format: str
    names: tuple[str, ...]
    num_points_in_file: int
    dropped_nonfinite: int
    encoding: str = "binary"

    @property
    def num_points(self) -> int:
        """Rows of the returned array (points kept)."""
        return self.num_points_in_file - self.dropped_nonfinite
