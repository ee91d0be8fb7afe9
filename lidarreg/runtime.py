"""Process settings that make CPU work fast: the memory allocator and how idle threads wait.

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

:func:`openmp_wait` sets how torch's OpenMP threads wait between parallel regions, for a
process that has not loaded torch yet (the runtime reads it once, when it loads). A
registration runs some 1,600 short parallel regions (element-wise operations on images and
clouds, small matrix products). Threads that sleep at once after each (``"passive"``,
``OMP_WAIT_POLICY=PASSIVE``) must be woken for the next, tens of microseconds each on a
virtual machine; threads that spin a while first (``"spin"``: ``GOMP_SPINCOUNT`` = 10000, about
a hundred microseconds, then sleep) are awake for the next region, and on idle cores a
registration then takes about a sixth less time than spinning only briefly (``"brief"``, 1000). But
a thread that spins where another process needs the core takes the core from it: with one of
two cores busy, a registration took about four times as long spinning (10000) as waiting
passively. ``"auto"`` chooses between the two when it is called: ``"spin"`` where the CPUs this
process may run on are idle (:func:`cpus_busy` below half a CPU), ``"passive"`` where other
processes keep them busy (and ``"brief"`` where it cannot tell: not Linux). It looks once, at
the start; a process that runs for long on a machine whose load changes should choose itself.
The ``lidarreg`` commands use ``"auto"``, and ``"passive"`` for training (long steps of large
operations, on shared cores), unless the environment sets either variable (measured in
docs/recipes.md, Speed on the CPU). ``GOMP_SPINCOUNT`` is GNU OpenMP's (the runtime of the PyPI
torch for Linux); other runtimes read the policy only. It changes no result.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
import time

__all__ = ["OPENMP_POLICIES", "OPENMP_WAITS", "auto_wait", "cpus_busy", "keep_freed_memory", "keeps_freed_memory", "openmp_wait",
           "release_freed_memory"]

#: the environment of each :func:`openmp_wait` policy
OPENMP_WAITS: dict[str, dict[str, str]] = {
    "passive": {"OMP_WAIT_POLICY": "PASSIVE"},
    "brief": {"OMP_WAIT_POLICY": "PASSIVE", "GOMP_SPINCOUNT": "1000"},
    "spin": {"OMP_WAIT_POLICY": "PASSIVE", "GOMP_SPINCOUNT": "10000"},
}
#: every policy :func:`openmp_wait` takes: those of :data:`OPENMP_WAITS`, and ``"auto"`` (one of them by the load)
OPENMP_POLICIES: tuple[str, ...] = (*OPENMP_WAITS, "auto")
#: other processes' load (CPUs) from which ``"auto"`` waits passively instead of spinning
BUSY_CPUS = 0.5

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


def cpus_busy(interval: float = 0.1) -> float | None:
    """How many of the CPUs this process may run on other processes keep busy now.

    Reads the CPUs' time counters (``/proc/stat``) twice, ``interval`` seconds apart (this
    process sleeps meanwhile), and sums the busy share of each CPU of the process's affinity
    set: 0.0 on idle CPUs, 1.0 where one CPU was busy all the time. None where there is no
    ``/proc/stat`` (not Linux) or it cannot be read.
    """
    if interval <= 0:
        raise ValueError(f"interval must be positive, got {interval!r}")
    try:
        cpus = os.sched_getaffinity(0)
        before = _cpu_times(cpus)
        time.sleep(interval)
        after = _cpu_times(cpus)
    except (OSError, AttributeError, ValueError):
        return None
    busy = 0.0
    for cpu, (idle0, total0) in before.items():
        idle1, total1 = after.get(cpu, (idle0, total0))
        if total1 > total0:
            busy += 1.0 - (idle1 - idle0) / (total1 - total0)
    return busy


def _cpu_times(cpus: set[int]) -> dict[int, tuple[int, int]]:
    """``{cpu: (idle + iowait ticks, all ticks)}`` of the CPUs ``cpus`` from ``/proc/stat``."""
    times = {}
    with open("/proc/stat") as f:
        for line in f:
            name, *fields = line.split()
            if not name.startswith("cpu") or name == "cpu":
                continue
            cpu = int(name[3:])
            if cpu in cpus:
                ticks = [int(x) for x in fields[:8]]  # user nice system idle iowait irq softirq steal
                times[cpu] = (ticks[3] + ticks[4], sum(ticks))
    if not times:
        raise ValueError("no CPU of the affinity set in /proc/stat")
    return times


def auto_wait(busy: float | None) -> str:
    """The policy ``"auto"`` takes for ``busy`` CPUs used by other processes (:func:`cpus_busy`):
    ``"spin"`` below :data:`BUSY_CPUS`, ``"passive"`` from it, ``"brief"`` where unknown (None)."""
    if busy is None:
        return "brief"
    return "spin" if busy < BUSY_CPUS else "passive"


def openmp_wait(policy: str) -> bool:
    """Set how torch's idle OpenMP threads wait: ``"passive"``, ``"brief"``, ``"spin"``, or
    ``"auto"`` (one of those by the load of the CPUs now, :func:`auto_wait`; module docstring).

    Call it before torch is imported: the OpenMP runtime reads its environment once, when it
    loads. A setting of the environment (``OMP_WAIT_POLICY`` or ``GOMP_SPINCOUNT``) wins.

    Returns:
        True where the policy is set; False where the environment sets one of the variables
        or torch is loaded already (nothing is changed then).

    Raises:
        ValueError: an unknown policy.
    """
    if policy not in OPENMP_POLICIES:
        raise ValueError(f"policy must be one of {sorted(OPENMP_POLICIES)}, got {policy!r}")
    if "torch" in sys.modules or any(k in os.environ for k in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")):
        return False
    if policy == "auto":
        policy = auto_wait(cpus_busy())
    os.environ.update(OPENMP_WAITS[policy])
    return True
