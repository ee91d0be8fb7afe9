"""The ``lidarreg`` command line (typer): one module per command, registered on one app.

Every command has ``--help`` with an example; long-running ones show a progress bar;
``--json`` prints machine-readable output. User errors exit with status 2 and one line
naming the problem (no traceback).

Before torch loads, the commands set how its idle OpenMP threads wait
(:func:`lidarreg.runtime.openmp_wait`) unless the environment sets it: ``lidarreg train``
waits passively (``OMP_WAIT_POLICY=PASSIVE``: idle threads sleep, so training does not collapse
when another process holds a core; on two CPU cores a training step of ``regformer_pp_kitti``,
64 x 1792, batch 1, 2 threads, took 0.89 s idle and 2.95 s with one core busy by default,
against 0.92 s and 1.46 s passive), the other commands choose by the load of the CPUs when
they start (``"auto"``): where they are idle, the threads spin about a hundred microseconds
before they sleep (registration runs many short parallel regions, and waking sleeping threads
for each costs about a third of its time on an idle machine); where another process keeps them
busy, the threads wait passively (a spinning thread would take the core that process needs).

Every command also lets ``malloc`` keep freed memory for reuse
(:func:`lidarreg.runtime.keep_freed_memory`): large tensors then no longer come as fresh,
zeroed pages from the kernel each time, which cost about a quarter of a training step and
of a registration on the CPU.
"""

from __future__ import annotations

from collections.abc import Sequence

import typer

from . import bench, demo, evaluate, info, odometry, register, simulate, train  # noqa: F401  (register the commands)
from ..runtime import keep_freed_memory, openmp_wait
from ._app import UserError, app, run, user_errors

__all__ = ["UserError", "app", "main", "user_errors"]


@app.callback()
def _root(ctx: typer.Context) -> None:
    """LiDAR point-cloud registration with RegFormer / RegFormer++ layers."""
    openmp_wait("passive" if ctx.invoked_subcommand == "train" else "auto")  # before torch loads
    keep_freed_memory()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``lidarreg`` console script.

    With ``argv`` (e.g. ``["train", "tiny.yaml", "--max-steps", "2"]``) the command runs in this
    process and its exit status is returned instead of exiting (0: success, 2: a user error,
    reported on stderr): for scripts and notebooks, where the networks registered in the
    session are known to the command.
    """
    if argv is None:
        run()
        return 0
    try:
        run(argv)
    except SystemExit as exc:
        code = exc.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    return 0
