"""Building and loading the compiled kernels.

Kernels are compiled on first use with :func:`torch.utils.cpp_extension.load`
(ninja) and cached, keyed by the torch version, the Python version and a hash of
the sources and flags, so a changed source or torch triggers a rebuild and an
unchanged one loads in milliseconds.

Environment variables:

``LIDARREG_OPS_CACHE``
    Cache folder (default ``~/.cache/lidarreg_ops``). Point it at a shared folder
    that an ahead-of-time build (``python -m lidarreg_ops build``) filled.
``LIDARREG_OPS_NO_BUILD=1``
    Never compile: use kernels that are already in the cache, else the reference.
``LIDARREG_OPS_VERBOSE=1``
    Show the compiler output.
``LIDARREG_OPS_PORTABLE=1``
    Compile the C++ kernels for any CPU of the architecture instead of for this one. By
    default they are compiled with ``-march=native`` (the vector instructions this CPU has:
    AVX-512 or AVX2 rather than SSE2; 1.2-2.5x faster kernels with the same results, bit
    for bit, since no operation is contracted or reordered) and cached under a key that
    includes the CPU, so that a cache shared by different machines keeps one build each; a
    compiler that rejects the flag gets the portable build. Set this where one build must
    run on several kinds of CPU.
``TORCH_CUDA_ARCH_LIST``, ``CUDA_HOME``
    As for any PyTorch extension. Without a GPU, an explicit CUDA build defaults
    to ``TORCH_CUDA_ARCH_LIST="8.0;9.0"``.

A failed build never raises from the ops: it warns once
(:class:`LidarregOpsBuildWarning`) and the op falls back to the reference.
"""

from __future__ import annotations

import hashlib
import os
import platform
import shutil
import sys
import threading
import warnings
from pathlib import Path

import torch

from . import _library

__all__ = [
    "LidarregOpsBuildWarning",
    "build",
    "cache_dir",
    "ensure_loaded",
    "extension_status",
    "kernel_unavailable_reason",
]

_CSRC = Path(__file__).resolve().parent / "csrc"

_EXTENSIONS: dict[str, dict] = {
    "cpu": {
        "name": "lidarreg_ops_cpu",
        "sources": [
            "window_select_k/window_select_k_cpu.cpp",
            "range_scatter/range_scatter_cpu.cpp",
            "neighbour_mlp_max/neighbour_mlp_max_cpu.cpp",
            "shift_overlap/shift_overlap_cpu.cpp",
            "rotate_cells/rotate_cells_cpu.cpp",
            "slot_max/slot_max_cpu.cpp",
            "window_moments/window_moments_cpu.cpp",
            "cell_height_span/cell_height_span_cpu.cpp",
            "ground_cells/ground_cells_cpu.cpp",
            "scan_rings/scan_rings_cpu.cpp",
            "group_median/group_median_cpu.cpp",
            "range_columns/range_columns_cpu.cpp",
            "zero_rows/zero_rows_cpu.cpp",
        ],
        # no FP contraction: the kernels must round exactly like the reference
        "extra_cflags": ["-O3", "-fopenmp", "-ffp-contract=off"],
        "extra_ldflags": ["-fopenmp"],
    },
    "cuda": {
        "name": "lidarreg_ops_cuda",
        "sources": [
            "window_select_k/window_select_k.cu",
            "range_scatter/range_scatter.cu",
        ],
        "extra_cflags": ["-O3", "-ffp-contract=off"],
        "extra_cuda_cflags": ["-O3", "--fmad=false"],
        "extra_ldflags": [],
    },
}

#: the flags that compile the C++ kernels for the CPU they are built on (see LIDARREG_OPS_PORTABLE)
_NATIVE_CFLAGS = ["-march=native"]

_lock = threading.Lock()
_status: dict[str, str | None] = {}  # kind -> None (loaded) or the reason it is not
_flavour: dict[str, str] = {}  # kind -> "native" (compiled for this CPU) or "portable", once loaded
_warned: set[str] = set()
_op_reasons: dict[tuple[str, str], str | None] = {}  # (op, kind) -> None or reason


class LidarregOpsBuildWarning(UserWarning):
    """A kernel could not be built or loaded; the reference implementation is used."""


def cache_dir() -> Path:
    """Root folder of the kernel cache (``$LIDARREG_OPS_CACHE`` or ``~/.cache/lidarreg_ops``)."""
    env = os.environ.get("LIDARREG_OPS_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "lidarreg_ops"


def _portable() -> bool:
    return os.environ.get("LIDARREG_OPS_PORTABLE", "") not in ("", "0")


def _cpu_identity() -> str:
    """The CPU model and its instruction-set flags (what ``-march=native`` compiles for)."""
    try:
        info = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        info = ""
    wanted = ("vendor_id", "model name", "flags", "Features", "CPU part")
    first = {}
    for line in info.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key in wanted and key not in first:
            first[key] = value.strip()
    return repr(sorted(first.items())) if first else f"{platform.machine()} {platform.processor()}"


def _cflags(kind: str, native: bool) -> list[str]:
    flags = list(_EXTENSIONS[kind]["extra_cflags"])
    return flags + _NATIVE_CFLAGS if native and kind == "cpu" else flags


def _build_dir(kind: str, native: bool = False) -> Path:
    spec = _EXTENSIONS[kind]
    h = hashlib.sha256()
    for path in sorted(_CSRC.rglob("*")):
        if path.suffix in (".h", ".cpp", ".cu"):
            h.update(str(path.relative_to(_CSRC)).encode())
            h.update(path.read_bytes())
    h.update(repr(sorted((k, str(v)) for k, v in spec.items())).encode())
    if kind == "cuda":
        h.update(os.environ.get("TORCH_CUDA_ARCH_LIST", "").encode())
    if native and kind == "cpu":
        h.update(repr(_NATIVE_CFLAGS).encode())
        h.update(_cpu_identity().encode())
    tag = f"torch{torch.__version__}-py{sys.version_info[0]}{sys.version_info[1]}"
    return cache_dir() / tag / f"{spec['name']}-{h.hexdigest()[:16]}"


def _find_cuda_home() -> str | None:
    """A CUDA toolkit folder with ``bin/nvcc`` and the runtime library, or None."""
    import torch.utils.cpp_extension as cpp

    candidates = [os.environ.get("CUDA_HOME"), os.environ.get("CUDA_PATH"), "/usr/local/cuda", cpp.CUDA_HOME]
    nvcc = shutil.which("nvcc")
    if nvcc:
        candidates.append(str(Path(nvcc).resolve().parent.parent))
    for c in candidates:
        if not c:
            continue
        home = Path(c)
        has_runtime = any((home / lib).glob("libcudart.so*") for lib in ("lib64", "lib", "targets/x86_64-linux/lib"))
        if (home / "bin" / "nvcc").exists() and has_runtime:
            return str(home)
    return None


def _compile(kind: str, verbose: bool) -> None:
    """Load the extension from the cache, else build it: the C++ kernels for this CPU first
    (unless ``LIDARREG_OPS_PORTABLE``), the portable build if the compiler rejects that."""
    native_failed = None
    if kind == "cpu" and not _portable():
        native_dir = _build_dir(kind, native=True)
        marker = native_dir / "native-build-failed"  # tried before: not again
        if not marker.exists():
            try:
                _compile_with(kind, verbose, native_dir, native=True)
                _flavour[kind] = "native"
                return
            except Exception as exc:  # noqa: BLE001 - e.g. a compiler without -march=native
                native_failed = f"{type(exc).__name__}: {exc}\n"
                if verbose:
                    print(f"lidarreg_ops: the build for this CPU failed ({type(exc).__name__}); building the portable one")
    _compile_with(kind, verbose, _build_dir(kind), native=False)
    if kind == "cpu":
        _flavour[kind] = "portable"
    if native_failed is not None and os.environ.get("LIDARREG_OPS_NO_BUILD", "") in ("", "0"):
        # only the flag failed (the portable build worked): remember it for later processes
        marker.parent.mkdir(parents=True, exist_ok=True)
        marker.write_text(native_failed)


def _compile_with(kind: str, verbose: bool, build_dir: Path, native: bool) -> None:
    """Load or build the extension of ``kind`` in ``build_dir`` (:func:`_build_dir` of ``native``)."""
    spec = _EXTENSIONS[kind]
    # a name of its own: a process that tries both builds loads each under its own name
    name = spec["name"] + ("_native" if native else "")
    build_dir.mkdir(parents=True, exist_ok=True)
    so = build_dir / f"{name}.so"
    if so.exists():
        torch.ops.load_library(str(so))
        return
    if os.environ.get("LIDARREG_OPS_NO_BUILD", "") not in ("", "0"):
        raise RuntimeError(f"not in the cache ({build_dir}) and LIDARREG_OPS_NO_BUILD is set")
    import torch.utils.cpp_extension as cpp  # imported late: slow, and it logs about CUDA

    kwargs = {}
    if kind == "cuda":
        home = _find_cuda_home()
        if home is None:
            raise RuntimeError("no CUDA toolkit (nvcc) found; set CUDA_HOME")
        cpp.CUDA_HOME = home  # cpp_extension reads this module global
        if not torch.cuda.is_available() and not os.environ.get("TORCH_CUDA_ARCH_LIST"):
            os.environ["TORCH_CUDA_ARCH_LIST"] = "8.0;9.0"
        kwargs["extra_cuda_cflags"] = list(spec["extra_cuda_cflags"])
    cpp.load(
        name=name,
        sources=[str(_CSRC / s) for s in spec["sources"]],
        extra_cflags=_cflags(kind, native),
        extra_ldflags=list(spec["extra_ldflags"]),  # (copies: cpp_extension may extend the lists it gets)
        extra_include_paths=[str(_CSRC)],
        build_directory=str(build_dir),
        is_python_module=False,
        verbose=verbose,
        **kwargs,
    )


def ensure_loaded(kind: str, *, force: bool = False) -> str | None:
    """Build (if needed) and load the ``"cpu"`` or ``"cuda"`` extension.

    Returns ``None`` when the kernels are available, else the reason they are
    not. Never raises for a build failure: it warns once per kind and remembers
    the failure for the rest of the process.

    Args:
        kind: ``"cpu"`` or ``"cuda"``.
        force: build the CUDA extension even when no GPU is present (compile-only).
    """
    if kind not in _EXTENSIONS:
        raise ValueError(f"kind must be one of {tuple(_EXTENSIONS)}, got {kind!r}")
    if kind in _status:
        return _status[kind]
    with _lock:
        if kind in _status:
            return _status[kind]
        if kind == "cuda" and not force and not torch.cuda.is_available():
            # not cached: a GPU may appear later in the process (rare, but cheap to re-check)
            return "no CUDA device is available"
        verbose = os.environ.get("LIDARREG_OPS_VERBOSE", "") not in ("", "0")
        try:
            _compile(kind, verbose)
            reason = None
        except Exception as exc:  # noqa: BLE001 - any build problem means "fall back"
            first = str(exc).strip().splitlines()
            reason = f"{type(exc).__name__}: {first[-1] if first else ''}"
        _status[kind] = reason
        if reason is not None and kind not in _warned:
            _warned.add(kind)
            warnings.warn(
                f"lidarreg_ops: the {kind} kernels could not be built or loaded ({reason}); "
                "using the plain-PyTorch reference instead. Run `python -m lidarreg_ops build "
                f"{'--cuda ' if kind == 'cuda' else ''}--verbose` to see the compiler output.",
                LidarregOpsBuildWarning,
                stacklevel=3,
            )
        return reason


def kernel_unavailable_reason(op: str, kind: str) -> str | None:
    """``None`` if op ``lidarreg::<op>`` has a compiled ``kind`` kernel, else why not.

    The answer is cached in a plain dict after the first call, so that code traced by
    ``torch.compile`` only reads Python state (inside a trace nothing is built: call
    the op once eagerly first, or build ahead of time).
    """
    key = (op, kind)
    if key in _op_reasons:
        return _op_reasons[key]
    if torch.compiler.is_compiling():
        return "the kernels are not loaded yet (they are not built inside torch.compile)"
    reason = ensure_loaded(kind)
    if reason is None and not _library.has_kernel(op, kind):
        reason = f"the {kind} extension loaded but registered no {op} kernel"
    if reason is not None and kind == "cuda" and not torch.cuda.is_available():
        return reason  # not cached: a GPU may become visible later
    _op_reasons[key] = reason
    return reason


def build(kinds: tuple[str, ...] = ("cpu",), *, verbose: bool = True) -> dict[str, str | None]:
    """Ahead-of-time build into the cache (what ``python -m lidarreg_ops build`` runs).

    Returns:
        ``{kind: None | reason}``.
    """
    old = os.environ.get("LIDARREG_OPS_VERBOSE")
    if verbose:
        os.environ["LIDARREG_OPS_VERBOSE"] = "1"
    try:
        return {kind: ensure_loaded(kind, force=True) for kind in kinds}
    finally:
        if old is None:
            os.environ.pop("LIDARREG_OPS_VERBOSE", None)
        else:
            os.environ["LIDARREG_OPS_VERBOSE"] = old


def extension_status() -> dict[str, object]:
    """What is built and loaded, for diagnostics (``python -m lidarreg_ops info``)."""
    return {
        "cache_dir": str(cache_dir()),
        "cpu": _status.get("cpu", "not loaded yet"),
        "cpu_build": _flavour.get("cpu", "not loaded yet"),
        "cuda": _status.get("cuda", "not loaded yet"),
        "cpu_kernels": {op: _library.has_kernel(op, "cpu") for op in ("window_select_k", "range_scatter")},
        "cuda_kernels": {op: _library.has_kernel(op, "cuda") for op in ("window_select_k", "range_scatter")},
        "cuda_available": torch.cuda.is_available(),
    }
