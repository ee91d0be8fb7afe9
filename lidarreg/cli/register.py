"""``lidarreg register``: register two point files and print the 4x4 source -> target transform.

Also home of :func:`resolve_method`, the method options shared by ``register``, ``eval``
and ``odometry``.
"""

from __future__ import annotations

import time
from typing import Any, Optional

import numpy as np
import typer

from ._app import UserError, app, echo_json, user_errors

METHOD_HELP = (
    "gicp, icp, gicp-multiscale or kiss-icp (classical), 'pretrained' (the bundled RegFormer++), a bundled "
    "or recipes model name, or a checkpoint path"
)
REFINE_HELP = (
    "polish the method's estimate: none (the method alone) or gicp (GICP started from the estimate, "
    "correspondences up to 3 m then 1 m: pulls in an estimate 1-2 m off)"
)


def check_refine(refine: Optional[str]) -> Optional[str]:
    """``--refine``: ``None`` for none, else a refiner name; a :class:`UserError` for an unknown one."""
    from ..baselines import REFINERS

    if refine is None or refine == "none":
        return None
    if refine not in REFINERS:
        raise UserError(f"--refine: expected none or {', '.join(REFINERS)}, got {refine!r}")
    return refine


def resolve_method(method: Optional[str] = None, model: Optional[str] = None, checkpoint: Optional[str] = None,
                   sensor: Optional[str] = None, refine: Optional[str] = None) -> Any:
    """The harness method of the CLI options (``--refine gicp``: polished by GICP), with every
    input problem as a :class:`UserError`."""
    from ..baselines import baseline_name
    from ..evaluate import get_method

    if sum(x is not None for x in (method, model, checkpoint)) > 1:
        raise UserError("give only one of --method, --model and --checkpoint")
    refine = check_refine(refine)
    if sensor is not None:
        import lidarreg

        if sensor not in lidarreg.list_sensors():
            raise UserError(f"--sensor: unknown preset {sensor!r}; presets: {', '.join(lidarreg.list_sensors())}")
    if baseline_name(method) is not None:
        if sensor is not None:
            raise UserError(f"--sensor only applies to learned models, not to {method}")
        try:
            return get_method(method, refine=refine)
        except ImportError as exc:  # kiss-icp is an optional dependency
            raise UserError(str(exc)) from exc
    from recipes import CheckpointError  # learned methods only: the classical ones do not need recipes

    try:
        with user_errors():
            return get_method(method, model=model, checkpoint=checkpoint, sensor=sensor, refine=refine)
    except CheckpointError as exc:
        raise UserError(str(exc)) from exc
    except UserError as exc:
        if model is None and checkpoint is None and method in (None, "pretrained", "bundled"):
            raise UserError(f"{exc}; or choose a method: --method gicp, --checkpoint PATH, ...") from exc
        raise


def read_scan(path: str, what: str) -> np.ndarray:
    """The points of a file, or a :class:`UserError` naming it (missing, truncated, empty)."""
    from ..io import read_points

    with user_errors(what):
        points = read_points(path)
    if points.shape[0] == 0:
        raise UserError(f"{what}: {path}: the file holds no points")
    return points


@app.command()
def register(
    source: str = typer.Argument(..., help="the source scan (any supported point format)"),
    target: str = typer.Argument(..., help="the target scan"),
    model: Optional[str] = typer.Option(None, "--model", help="a bundled or recipes model name"),
    checkpoint: Optional[str] = typer.Option(None, "--checkpoint", help="a checkpoint written by recipes.save_model"),
    method: Optional[str] = typer.Option(None, "--method", help=METHOD_HELP),
    sensor: Optional[str] = typer.Option(None, "--sensor", help="run a learned model with this sensor preset (hdl64, vlp16, ...)"),
    refine: str = typer.Option("none", "--refine", help=REFINE_HELP),
    as_json: bool = typer.Option(False, "--json", help='print {"transform": 4x4 rows, "seconds": s, "method": name}'),
) -> None:
    """Register SOURCE onto TARGET: print the 4x4 that maps source points into the target frame.

    Without --model / --checkpoint / --method the bundled RegFormer++ weights are used;
    --refine gicp polishes their estimate with GICP. The time is that of the registration
    alone (reading the files excluded).

    Examples:

      lidarreg register 000001.bin 000000.bin

      lidarreg register 000010.bin 000000.bin --refine gicp

      lidarreg register a.pcd b.pcd --method gicp --json

      lidarreg register a.bin b.bin --checkpoint model.safetensors --sensor vlp16
    """
    src = read_scan(source, "source")
    tgt = read_scan(target, "target")
    fn = resolve_method(method, model, checkpoint, sensor, refine)
    t0 = time.perf_counter()
    T = np.asarray(fn(src, tgt, None), dtype=np.float64)
    seconds = time.perf_counter() - t0
    if as_json:
        echo_json({"transform": T.tolist(), "seconds": seconds, "method": fn.name})
        return
    typer.echo(f"# {fn.name}: {source} -> {target} (maps source points into the target frame)")
    for row in T:
        typer.echo(" ".join(f"{v: .9f}" for v in row))
    typer.echo(f"# time: {seconds * 1e3:.1f} ms")
