"""lidarreg_ops: the custom ops of lidarreg, importable without any build.

Each op is a Python function that checks its inputs and dispatches to one of its
implementations:

| op | reference | C++ | CUDA | ``backend`` argument |
|---|---|---|---|---|
| ``window_select_k`` | ``reference.window_select_k`` | C++/OpenMP kernel | CUDA kernel | ``None``, ``"reference"``, ``"cpu"``, ``"cuda"`` |
| ``range_scatter`` | ``reference.range_scatter`` | C++/OpenMP kernel | CUDA kernel | ``None``, ``"reference"``, ``"cpu"``, ``"cuda"`` |
| ``knn_points``, ``radius_search`` | ``reference.knn`` | none (``"cpu"`` runs scipy's cKDTree) | none (``"cuda"`` runs KeOps) | ``None``, ``"reference"``, ``"cpu"``, ``"cuda"``, ``"keops"`` |
| ``neighbour_mlp_max`` | ``reference.neighbour_mlp_max`` | C++/OpenMP kernel (forward and backward) | none (the reference runs) | ``None``, ``"reference"``, ``"cpu"`` |
| ``shift_overlap`` | ``reference.shift_overlap`` | C++/OpenMP kernel (sparse kernels) | none (the reference runs) | ``None``, ``"reference"``, ``"cpu"`` |
| ``rotate_cells`` | ``reference.rotate_cells`` | C++/OpenMP kernel | none (the reference runs) | ``None``, ``"reference"``, ``"cpu"`` |
| ``slot_max`` | ``reference.slot_max`` | C++/OpenMP kernel (forward and backward) | none (the reference runs) | ``None``, ``"reference"``, ``"cpu"`` |
| ``cell_height_span`` | ``reference.cell_height_span`` | C++/OpenMP kernel | none (the reference runs) | ``None``, ``"reference"``, ``"cpu"`` |
| ``window_moments`` | ``reference.window_moments`` | C++/OpenMP kernel | none (the reference runs) | ``None``, ``"reference"``, ``"cpu"`` |
| ``scan_rings`` | ``reference.scan_rings`` | C++ kernel (one sequential pass) | none (the reference runs) | ``None``, ``"reference"``, ``"cpu"`` |
| ``group_median`` | ``reference.group_median`` | C++/OpenMP kernel (a counting sort, then a selection per group) | none (the reference runs) | ``None``, ``"reference"``, ``"cpu"`` |
| ``range_columns`` | ``reference.range_columns`` | C++/OpenMP kernel (one pass) | none (the reference runs) | ``None``, ``"reference"``, ``"cpu"`` |
| ``zero_rows`` | ``reference.zero_rows`` | C++/OpenMP kernel (branch-free, differentiable) | none (the reference runs) | ``None``, ``"reference"``, ``"cpu"`` |
| ``cell_lowest_z``, ``cell_plane_sums`` | ``reference.ground_cells`` | C++/OpenMP kernels | none (the reference runs) | ``None``, ``"reference"``, ``"cpu"`` |
| ``gather_points`` | none (the op is plain PyTorch) | none | none | none |

The references (:mod:`lidarreg_ops.reference`) are plain PyTorch on any device: the
fallback and the test oracle. The C++ and CUDA kernels (``csrc/<op>/``) are compiled on
first use and cached (see :mod:`lidarreg_ops._build`); if a build fails the op warns once
and uses the reference. ``backend=None`` picks the kernel of the inputs' device when it
can run, else the reference.
"""

from ._backend import BACKENDS, BackendUnavailableError
from ._build import LidarregOpsBuildWarning, build, cache_dir, ensure_loaded, extension_status
from .cell_height_span import cell_height_span
from .gather import gather_points
from .ground_cells import cell_lowest_z, cell_plane_sums
from .group_median import group_median
from .knn import knn_points, radius_search
from .neighbour_mlp_max import neighbour_mlp_max
from .range_columns import range_columns
from .range_scatter import range_scatter
from .rotate_cells import rotate_cells
from .scan_rings import scan_rings
from .shift_overlap import shift_overlap
from .slot_max import slot_max
from .window_moments import window_moments
from .window_select_k import window_select_k
from .zero_rows import zero_rows

__all__ = [
    "BACKENDS",
    "BackendUnavailableError",
    "LidarregOpsBuildWarning",
    "build",
    "cache_dir",
    "cell_height_span",
    "cell_lowest_z",
    "cell_plane_sums",
    "ensure_loaded",
    "extension_status",
    "gather_points",
    "group_median",
    "knn_points",
    "neighbour_mlp_max",
    "radius_search",
    "range_columns",
    "range_scatter",
    "rotate_cells",
    "scan_rings",
    "shift_overlap",
    "slot_max",
    "window_moments",
    "window_select_k",
    "zero_rows",
]
