"""``torch.library`` registration of the compiled ops (namespace ``lidarreg``).

The schemas and the fake (meta) implementations live here, in Python, so that
``torch.compile`` and ``torch.export`` can trace through the ops whether or not a
kernel was built. The C++ and CUDA extensions only add ``CPU`` / ``CUDA`` kernels
(``TORCH_LIBRARY_IMPL``) to these schemas when they are loaded.
"""

from __future__ import annotations

import torch

__all__ = ["LIB", "has_kernel"]

LIB = torch.library.Library("lidarreg", "DEF")
LIB.define(
    "window_select_k(Tensor ref, Tensor centers, Tensor query, int kh, int kw, int k, "
    "float max_dist2, bool wrap) -> (Tensor, Tensor)"
)
LIB.define("range_scatter(Tensor cell, Tensor key, int num_cells) -> Tensor")
LIB.define(
    "neighbour_mlp_max(Tensor points, Tensor centers, Tensor idx, Tensor[] weights, Tensor[] biases) "
    "-> (Tensor, Tensor)"
)
LIB.define(
    "neighbour_mlp_max_backward(Tensor points, Tensor centers, Tensor idx, Tensor arg, Tensor grad_out, "
    "Tensor[] weights, Tensor[] biases) -> Tensor[]"
)
LIB.define("shift_overlap(Tensor image, Tensor kernels, int max_shift) -> Tensor")
LIB.define("rotate_cells(Tensor cells, Tensor cos, Tensor sin, Tensor? centre) -> Tensor")
LIB.define("slot_max(Tensor x) -> (Tensor, Tensor)")
LIB.define("cell_height_span(Tensor xyz, Tensor mask, float cell, float extent, int grid) -> Tensor")
LIB.define(
    "window_moments(Tensor image, Tensor mask, Tensor centres, float radius, int sh, int sw, int kr, int kc, "
    "int dh, int dw, int ph, int pw, bool wrap) -> (Tensor, Tensor, Tensor, Tensor)"
)
LIB.define("cell_lowest_z(Tensor xyz, Tensor mask, float cell, float r_min, float r_max, int grid) -> Tensor")
LIB.define(
    "cell_plane_sums(Tensor xyz, Tensor mask, Tensor coef, float cell, float r_min, float r_max, int grid, "
    "float band) -> (Tensor, Tensor)"
)
LIB.define("scan_rings(Tensor az, Tensor elev, float max_jump, int reach) -> (Tensor, Tensor)")
LIB.define("group_median(Tensor values, Tensor groups, int num_groups) -> (Tensor, Tensor)")
LIB.define("zero_rows(Tensor x, Tensor mask) -> Tensor")
LIB.define(
    "range_columns(Tensor x, Tensor finite, Tensor az, Tensor elev, int width, float min_range, float max_range) "
    "-> (Tensor, Tensor, Tensor, Tensor)"
)
LIB.define("slot_max_backward(Tensor grad, Tensor index, int k) -> Tensor")


@torch.library.register_fake("lidarreg::window_select_k")
def _window_select_k_fake(ref, centers, query, kh, kw, k, max_dist2, wrap):
    B, Q = centers.shape[0], centers.shape[1]
    return (
        centers.new_empty((B, Q, k), dtype=torch.long),
        ref.new_empty((B, Q, k)),
    )


@torch.library.register_fake("lidarreg::range_scatter")
def _range_scatter_fake(cell, key, num_cells):
    return cell.new_empty((num_cells,), dtype=torch.long)


@torch.library.register_fake("lidarreg::neighbour_mlp_max")
def _neighbour_mlp_max_fake(points, centers, idx, weights, biases):
    B, S, C = centers.shape[0], centers.shape[1], weights[-1].shape[0]
    return points.new_empty((B, S, C)), idx.new_empty((B, S, C))


@torch.library.register_fake("lidarreg::neighbour_mlp_max_backward")
def _neighbour_mlp_max_backward_fake(points, centers, idx, arg, grad_out, weights, biases):
    out = []
    for w, b in zip(weights, biases):
        out += [w.new_empty(w.shape), b.new_empty(b.shape)]
    return out


@torch.library.register_fake("lidarreg::shift_overlap")
def _shift_overlap_fake(image, kernels, max_shift):
    n = 2 * max_shift + 1
    return image.new_empty((kernels.shape[0], kernels.shape[1], n, n), dtype=torch.int32)


@torch.library.register_fake("lidarreg::rotate_cells")
def _rotate_cells_fake(cells, cos, sin, centre):
    B, G = cells.shape[0], cells.shape[-1]
    return cells.new_empty((B, cos.shape[1], G, G))


@torch.library.register_fake("lidarreg::slot_max")
def _slot_max_fake(x):
    n, _, C = x.shape
    return x.new_empty((n, C)), x.new_empty((n, C), dtype=torch.long)


@torch.library.register_fake("lidarreg::slot_max_backward")
def _slot_max_backward_fake(grad, index, k):
    n, C = grad.shape
    return grad.new_empty((n, k, C))


@torch.library.register_fake("lidarreg::cell_height_span")
def _cell_height_span_fake(xyz, mask, cell, extent, grid):
    return xyz.new_empty((xyz.shape[0], grid, grid))


@torch.library.register_fake("lidarreg::window_moments")
def _window_moments_fake(image, mask, centres, radius, sh, sw, kr, kc, dh, dw, ph, pw, wrap):
    B, h, w = centres.shape[0], centres.shape[1], centres.shape[2]
    return (centres.new_empty((B, h, w), dtype=torch.int32), centres.new_empty((B, h, w, 3), dtype=torch.float64),
            centres.new_empty((B, h, w, 6), dtype=torch.float64), centres.new_empty((B, h, w), dtype=torch.int32))


@torch.library.register_fake("lidarreg::cell_lowest_z")
def _cell_lowest_z_fake(xyz, mask, cell, r_min, r_max, grid):
    return xyz.new_empty((xyz.shape[0], grid * grid))


@torch.library.register_fake("lidarreg::cell_plane_sums")
def _cell_plane_sums_fake(xyz, mask, coef, cell, r_min, r_max, grid, band):
    B = xyz.shape[0]
    return xyz.new_empty((B, grid * grid, 3)), xyz.new_empty((B, grid * grid), dtype=torch.long)


@torch.library.register_fake("lidarreg::group_median")
def _group_median_fake(values, groups, num_groups):
    return values.new_empty((num_groups,)), groups.new_empty((num_groups,))


@torch.library.register_fake("lidarreg::range_columns")
def _range_columns_fake(x, finite, az, elev, width, min_range, max_range):
    n = x.shape[1]
    return (x.new_empty((n,), dtype=torch.float32), x.new_empty((n,), dtype=torch.long),
            x.new_empty((n,), dtype=torch.int8), x.new_empty((n,)))


@torch.library.register_fake("lidarreg::zero_rows")
def _zero_rows_fake(x, mask):
    return torch.empty_like(x, memory_format=torch.contiguous_format)


@torch.library.register_fake("lidarreg::scan_rings")
def _scan_rings_fake(az, elev, max_jump, reach):
    return az.new_empty(az.shape, dtype=torch.long), az.new_empty((2,), dtype=torch.long)


def has_kernel(op: str, device_type: str) -> bool:
    """Whether a compiled kernel for ``lidarreg::<op>`` is registered for a device type."""
    key = {"cpu": "CPU", "cuda": "CUDA"}[device_type]
    return torch._C._dispatch_has_kernel_for_dispatch_key(f"lidarreg::{op}", key)
