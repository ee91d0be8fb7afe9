"""Plain-PyTorch references of the ops with compiled kernels (``gather_points`` is plain PyTorch
itself): the CPU fallback and the test oracle."""

from . import knn, range_scatter, window_select_k

__all__ = ["knn", "range_scatter", "window_select_k"]
