"""Helpers shared by the benchmark scripts: timing, peak memory, real data."""

from __future__ import annotations

import gc
import statistics
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def kitti_scan(frame: int) -> np.ndarray:
    """(N, 4) float32 KITTI scan from ../shared/data; exits with a clear message if missing."""
    path = DATA / "kitti_hdl64_6frames" / f"{frame:06d}.bin"
    if not path.exists():
        raise SystemExit(f"benchmark data not found: {path} (the shared data folder sits beside the project root)")
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def median_ms(fn: Callable[[], object], device: torch.device, repeat: int = 7, warmup: int = 2) -> float:
    """Median wall time of ``fn`` in milliseconds (after warm-up runs)."""
    for _ in range(warmup):
        fn()
    _sync(device)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def _read_hwm_kib() -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _reset_hwm() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")  # Linux: reset the peak RSS to the current RSS
        return True
    except OSError:
        return False


def peak_memory_mib(fn: Callable[[], object], device: torch.device) -> float | None:
    """Extra peak memory of one call of ``fn`` in MiB.

    CUDA: ``torch.cuda.max_memory_allocated`` above the memory in use before the call.
    CPU: the rise of the process's peak resident set (Linux ``VmHWM``, reset before the
    call). None where it cannot be measured.
    """
    gc.collect()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        before = torch.cuda.memory_allocated(device)
        fn()
        torch.cuda.synchronize(device)
        return (torch.cuda.max_memory_allocated(device) - before) / 2**20
    # freed memory that malloc keeps (lidarreg.runtime.keep_freed_memory) would serve the call
    # without any rise of the resident set: give it back first
    from lidarreg.runtime import release_freed_memory

    release_freed_memory()
    if not _reset_hwm():
        return None
    before = _read_hwm_kib()
    fn()
    after = _read_hwm_kib()
    if before is None or after is None:
        return None
    return max(0, after - before) / 1024


def print_table(rows: list[dict], columns: list[tuple[str, str, str]]) -> None:
    """Print dict rows as an aligned table; columns are (key, header, format)."""
    cells = [[h for _, h, _ in columns]]
    for r in rows:
        cells.append([("-" if r.get(k) is None else format(r[k], f)) for k, _, f in columns])
    widths = [max(len(c[i]) for c in cells) for i in range(len(columns))]
    for j, c in enumerate(cells):
        print("  ".join(v.rjust(w) if i else v.ljust(w) for i, (v, w) in enumerate(zip(c, widths))))
        if j == 0:
            print("  ".join("-" * w for w in widths))
