"""Process settings that make CPU work fast: the memory allocator.

A network step on the CPU allocates and frees tensors of tens of megabytes many times (the
refiner's neighbourhoods at the finest level are ``B x 16 x 224 x 10`` rows of 64 to 128
channels, in the forward and again in the backward). glibc's ``malloc`` serves every block
above its mmap threshold (at most 32 MiB) with a fresh ``mmap`` and returns it with
``munmap`` on free, so the kernel faults in and zeroes every page of every such tensor
again: on a two-core x86_64 CPU that halved the speed of the refiner's matrix products
(a (143360, 64) x (64, 128) product at 33 against 72 GFLOP/s) and cost a quarter of a
training step of ``regformer_pp_kitti``.

:func:`keep_freed_memory` makes ``malloc`` serve all blocks from its heap and keep freed
memory for reuse (``mallopt(M_MMAP_MAX, 0)``, ``mallopt(M_TRIM_THRESHOLD, -1)``). The
process then holds on to its peak memory until it exits, which is what a training run or a
registration command wants, and a library imported into a larger program should not decide
alone: so it is not done on ``import lidarreg``. The ``lidarreg`` commands and
:class:`lidarreg.train.Trainer` (``runtime.keep_freed_memory``, default on) call it; a
script that trains or registers through the Python API calls it once at its start:

>>> import lidarreg.runtime
>>> lidarreg.runtime.keep_freed_memory()  # doctest: +SKIP
True

It changes no result, only where memory comes from. Other C libraries (musl, macOS,
Windows) have no such switch; there it returns False and changes nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["keep_freed_memory", "keeps_freed_memory", "release_freed_memory"]

# glibc <malloc.h>
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
#: -1: never return free memory at the top of the heap to the system (glibc's "disables
#: trimming completely"). A finite threshold is not enough: the backward of a training step
#: frees more than a gigabyte of activations at once, which would all be returned, and the
#: next step would fault its pages in again.
_TRIM_THRESHOLD = -1

_applied = False


def _glibc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.gnu_get_libc_version.restype = ctypes.c_char_p
        libc.gnu_get_libc_version()  # glibc only (musl has no such function)
        return libc
    except (OSError, AttributeError):
        return None


def keep_freed_memory() -> bool:
    """Let ``malloc`` reuse freed memory instead of mapping fresh pages for every large tensor.

    Process-wide and not undone (the process keeps its peak memory until it exits); calling it
    again does nothing. Safe at any time: blocks allocated before keep their mapping.

    Returns:
        True where it is in effect (Linux with glibc), False where the C library has no such
        setting (nothing is changed then).
    """
    global _applied
    if _applied:
        return True
    libc = _glibc()
    if libc is None:
        return False
    libc.mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    if libc.mallopt(_M_MMAP_MAX, 0) != 1 or libc.mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD) != 1:
        return False
    _applied = True
    return True


def keeps_freed_memory() -> bool:
    """Whether :func:`keep_freed_memory` is in effect in this process."""
    return _applied


def release_freed_memory() -> bool:
    """Return the memory that ``malloc`` keeps free to the system now (``malloc_trim(0)``).

    For a long process that is done with its large tensors (a notebook after training), and
    before measuring a peak resident set. Keeping freed memory stays in effect. Returns False
    (and does nothing) where the C library has no such call.
    """
    libc = _glibc()
    if libc is None:
        return False
    libc.malloc_trim.argtypes = (ctypes.c_size_t,)
    libc.malloc_trim(0)
    return True
