"""File-name extensions understood by :mod:`lidarreg.data.io`."""

from __future__ import annotations

import os

__all__ = ["SUPPORTED_EXTENSIONS", "extension_of"]

#: Extensions :func:`read_points` accepts (matched case-insensitively).
#: ``.pcd.bin`` (nuScenes) is matched before ``.bin`` (KITTI).
SUPPORTED_EXTENSIONS: tuple[str, ...] = (
    ".bin",
    ".pcd.bin",
    ".pcd",
    ".ply",
    ".feather",
    ".npy",
    ".npz",
    ".las",
    ".laz",
)


def extension_of(path: str | os.PathLike[str]) -> str:
    """The lower-case extension of ``path`` (``".pcd.bin"`` counts as one); ``""`` if none."""
    name = os.path.basename(os.fspath(path)).lower()
    if name.endswith(".pcd.bin"):
        return ".pcd.bin"
    return os.path.splitext(name)[1]
