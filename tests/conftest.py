"""Shared fixtures: the real data in ../shared/data and the available backends."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
KITTI = DATA / "kitti_hdl64_6frames"


def need_data(*parts: str) -> Path:
    """Path under ../shared/data, or skip the test with the reason."""
    path = DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not found: {path} (the shared data folder sits beside the project root)")
    return path


def kitti_scan(frame: int = 0) -> np.ndarray:
    """(N, 4) float32 KITTI scan from ../shared/data (skips if missing)."""
    path = need_data("kitti_hdl64_6frames", f"{frame:06d}.bin")
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


def compiled_backends() -> list[str]:
    """The compiled backends usable in this process ("cpu" always attempted)."""
    from lidarreg_ops import _build

    out = []
    if _build.ensure_loaded("cpu") is None:
        out.append("cpu")
    if torch.cuda.is_available() and _build.ensure_loaded("cuda") is None:
        out.append("cuda")
    return out


def needs_cpu_kernels() -> None:
    """Skip the calling test where the C++ kernels are not built."""
    if "cpu" not in compiled_backends():
        pytest.skip("the C++ kernels are not built here")


def device_of(backend: str) -> torch.device:
    return torch.device("cuda" if backend == "cuda" else "cpu")


# every test that names a kernel backend runs it for cpu, and for cuda when present
KERNEL_BACKENDS = [
    "cpu",
    pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA GPU")),
]


@pytest.fixture
def kernel_backend(request):
    """Parametrised by KERNEL_BACKENDS; fails (not skips) if the CPU kernel did not build."""
    backend = request.param
    from lidarreg_ops import _build

    reason = _build.ensure_loaded(backend)
    assert reason is None, f"the {backend} kernels must build here: {reason}"
    return backend
