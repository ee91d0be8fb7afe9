"""``lidarreg.evaluation``: how well a registration method does, measured the same way for all.

* :mod:`lidarreg.evaluation.metrics`: RTE, RRE, registration recall and their summaries;
* :mod:`lidarreg.evaluation.harness`: any method (a learned model or a classical baseline)
  on the pairs of a protocol, timed and scored alike (``lidarreg eval``);
* :mod:`lidarreg.evaluation.odometry`: LiDAR odometry and the KITTI devkit metric
  (``lidarreg odometry``, ``lidarreg odometry-eval``);
* :mod:`lidarreg.evaluation.baselines`: the classical pipelines (GICP, ICP, multi-scale
  GICP, KISS-ICP) and the GICP polish;
* :mod:`lidarreg.evaluation.ground_truth`: ICP refinement of the ground-truth poses of a
  pair list;
* :mod:`lidarreg.evaluation.hard_set`: the hard simulated pairs the confidence is calibrated on;
* :mod:`lidarreg.evaluation.plots`: recall curves, trajectories, learning curves.

The modules load on first access.
"""

from __future__ import annotations

import importlib
from typing import Any

_SUBMODULES = frozenset({"baselines", "ground_truth", "hard_set", "harness", "metrics", "odometry", "plots"})


def __getattr__(name: str) -> Any:
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | _SUBMODULES)
