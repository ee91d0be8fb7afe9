"""Plain-PyTorch references of the ops with compiled kernels (``gather_points`` is plain PyTorch
itself): the CPU fallback and the test oracle."""

from . import (cell_height_span, ground_cells, group_median, knn, neighbour_mlp_max, range_columns, range_scatter,
               rotate_cells, scan_rings, shift_overlap, slot_max, window_moments, window_select_k,
               zero_rows)

__all__ = ["cell_height_span", "ground_cells", "group_median", "knn", "neighbour_mlp_max", "range_columns",
           "range_scatter", "rotate_cells", "scan_rings", "shift_overlap", "slot_max", "window_moments", "window_select_k",
           "zero_rows"]
