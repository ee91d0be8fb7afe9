"""``lidarreg.data``: where the scans and pairs come from.

* :mod:`lidarreg.data.io`: point files (``.bin``, ``.pcd``, ``.ply``, ``.npy`` / ``.npz``,
  ``.feather``, ``.las`` / ``.laz``) read and written with one call;
* :mod:`lidarreg.data.datasets`: KITTI odometry, nuScenes, Argoverse 2 and generic folders
  as sequences of scans with poses;
* :mod:`lidarreg.data.pairs`: the pair protocols of the registration benchmarks
  (frame gap, minimum distance, consecutive; published pair lists);
* :mod:`lidarreg.data.augment`: the training augmentation (ground truth updated);
* :mod:`lidarreg.data.sim`: a LiDAR simulator that writes KITTI-format drives with exact poses.

The subpackages load on first access (``lidarreg.data.sim``).
"""

from __future__ import annotations

import importlib
from typing import Any

_SUBMODULES = frozenset({"augment", "datasets", "io", "pairs", "sim"})


def __getattr__(name: str) -> Any:
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | _SUBMODULES)
