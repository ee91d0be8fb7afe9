"""Backend selection shared by every op.

Every op with compiled kernels takes ``backend=None | "reference" | "cpu" | "cuda"`` (``gather_points``
is plain PyTorch and takes none; the nearest-neighbour ops also accept ``"keops"``):

* ``"reference"``: plain PyTorch (any device). The fallback and the test oracle.
* ``"cpu"``: the compiled C++/OpenMP kernel (inputs must be on the CPU).
* ``"cuda"``: the compiled CUDA kernel (inputs must be on a CUDA device).
* ``None``: the best available backend for the device of the inputs: the compiled
  kernel of that device if it builds (or is already built), else the reference.

Naming a backend that cannot run raises :class:`BackendUnavailableError` (a
``RuntimeError``) that says why.
"""

from __future__ import annotations

from typing import Callable, Iterable

import torch

__all__ = ["BACKENDS", "BackendUnavailableError", "resolve_backend", "resolve_kernel_backend"]

BACKENDS = ("reference", "cpu", "cuda")


class BackendUnavailableError(RuntimeError):
    """Raised when a backend is named explicitly but cannot run here."""


def resolve_backend(
    op: str,
    backend: str | None,
    device: torch.device,
    available: Callable[[str], str | None],
    choices: Iterable[str] = BACKENDS,
    unsupported: str | None = None,
) -> str:
    """Pick the backend an op runs on.

    Args:
        op: op name, for messages.
        backend: what the caller asked for (``None`` = best available).
        device: device of the op's inputs.
        available: ``available(name)`` returns ``None`` if backend ``name`` can run,
            else a short reason why not. It may trigger a (cached) build.
        choices: the backend names this op accepts.
        unsupported: why the op's compiled kernels cannot take these inputs (a dtype, a
            gradient they do not compute), or ``None`` when they can: then ``None`` picks the
            reference and a named kernel raises.

    Returns:
        The backend name to run.
    """
    choices = tuple(choices)
    if backend is not None and backend not in choices:
        raise ValueError(f"{op}: backend must be None or one of {choices}, got {backend!r}")
    if unsupported is not None and backend != "reference":
        if backend is None:
            return "reference"
        raise BackendUnavailableError(f"{op}: backend={backend!r} cannot take these inputs: {unsupported}")
    if backend is None:
        native = "cuda" if device.type == "cuda" else "cpu" if device.type == "cpu" else None
        if native is not None and native in choices and available(native) is None:
            return native
        return "reference"
    if backend == "reference":
        return backend
    if backend in ("cpu", "cuda") and device.type != backend:
        raise BackendUnavailableError(
            f"{op}: backend={backend!r} needs inputs on a {backend} device, got tensors on {device}"
        )
    reason = available(backend)
    if reason is not None:
        raise BackendUnavailableError(f"{op}: backend={backend!r} is not available: {reason}")
    return backend


def resolve_kernel_backend(op: str, backend: str | None, device: torch.device,
                           choices: Iterable[str] = ("reference", "cpu")) -> str:
    """:func:`resolve_backend` for an op whose kernels are the compiled ``lidarreg::<op>``:
    their availability comes from the build, and traced code (``torch.compile``) runs the
    reference unless a backend is named."""
    from . import _build

    if backend is None and torch.compiler.is_compiling():
        backend = "reference"
    return resolve_backend(op, backend, device, lambda kind: _build.kernel_unavailable_reason(op, kind), choices)
