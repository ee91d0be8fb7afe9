"""``lidarreg register``: register two point files and print the 4x4 source -> target transform.

Also home of :func:`resolve_method`, the method options shared by ``register``, ``eval``
and ``odometry``.
"""

from __future__ import annotations

import time
import warnings
from typing import Any, List, Optional

import typer

from ._app import UserError, app, echo_json, user_errors

METHOD_HELP = (
    "gicp, icp, gicp-multiscale or kiss-icp (classical), bev-search (the bundled network's BEV search alone, "
    "no learned weight), 'pretrained' (the bundled RegFormer++), the name of pretrained weights or of a "
    "registered model, or a checkpoint path"
)
MODEL_HELP = "the name of pretrained weights or of a registered model (random weights: for smoke tests)"
CHECKPOINT_HELP = "a checkpoint written by lidarreg.save_model (any registered model)"
IMPORT_HELP = "import this module (or .py file) first: it registers networks of your own (repeatable)"


def import_option() -> Any:
    """The ``--import MODULE`` option of the commands that take a model."""
    return typer.Option([], "--import", help=IMPORT_HELP, show_default=False)


def import_modules(modules: Optional[List[str]]) -> None:
    """Import the ``--import`` modules (they register networks), or a :class:`UserError`."""
    if not modules:
        return
    from ..models.registry import import_models

    try:
        import_models(modules)
    except ImportError as exc:
        raise UserError(f"--import: {exc}") from exc
REFINE_HELP = (
    "polish the method's estimate: none (the method alone) or gicp (GICP started from the estimate, "
    "correspondences up to 3 m then 1 m: pulls in an estimate 1-2 m off)"
)


def check_refine(refine: Optional[str]) -> Optional[str]:
    """``--refine``: ``None`` for none, else a refiner name; a :class:`UserError` for an unknown one."""
    from ..evaluation.baselines import REFINERS

    if refine is None or refine == "none":
        return None
    if refine not in REFINERS:
        raise UserError(f"--refine: expected none or {', '.join(REFINERS)}, got {refine!r}")
    return refine


def resolve_method(method: Optional[str] = None, model: Optional[str] = None, checkpoint: Optional[str] = None,
                   sensor: Optional[str] = None, refine: Optional[str] = None,
                   imports: Optional[List[str]] = None) -> Any:
    """The harness method of the CLI options (``--refine gicp``: polished by GICP; ``--import``:
    modules that register networks), with every input problem as a :class:`UserError`."""
    from ..evaluation.baselines import baseline_name
    from ..evaluation.harness import get_method

    if sum(x is not None for x in (method, model, checkpoint)) > 1:
        raise UserError("give only one of --method, --model and --checkpoint")
    refine = check_refine(refine)
    if sensor is not None:
        from ..sensors import list_sensors

        if sensor not in list_sensors():
            raise UserError(f"--sensor: unknown preset {sensor!r}; presets: {', '.join(list_sensors())}")
    if baseline_name(method) is not None:
        if sensor is not None:
            raise UserError(f"--sensor only applies to learned models, not to {method}")
        try:
            return get_method(method, refine=refine)
        except ImportError as exc:  # kiss-icp is an optional dependency
            raise UserError(str(exc)) from exc
    from ..models.checkpoint import CheckpointError

    import_modules(imports)
    try:
        with user_errors():
            return get_method(method, model=model, checkpoint=checkpoint, sensor=sensor, refine=refine)
    except CheckpointError as exc:
        raise UserError(str(exc)) from exc
    except UserError as exc:
        if model is None and checkpoint is None and method in (None, "pretrained", "bundled"):
            raise UserError(f"{exc}; or choose a method: --method gicp, --checkpoint PATH, ...") from exc
        raise


def read_scan(path: str, what: str) -> Any:
    """The points of a file, or a :class:`UserError` naming it (missing, truncated, empty)."""
    from ..data.io import read_points

    with user_errors(what):
        points = read_points(path)
    if points.shape[0] == 0:
        raise UserError(f"{what}: {path}: the file holds no points")
    return points


def _network(fn: Any) -> Any:
    """The network behind a harness method (polished or not), or None for a classical method."""
    inner = getattr(fn, "method", fn)  # Refined -> its method
    return getattr(inner, "model", None)


def describe_method(fn: Any) -> dict[str, Any]:
    """``{"model", "sensor", "output_level"}`` of a harness method: the network's registered name,
    the sensor preset its projection uses and the level it outputs (None where they do not apply:
    a classical method has no model; the BEV search has a sensor, no level)."""
    from ..models.protocol import model_sensor

    net = _network(fn)
    inner = getattr(fn, "method", fn)
    projection = getattr(inner, "projection", None)
    info: dict[str, Any] = {"model": None, "sensor": None, "output_level": None}
    if net is not None:
        hook = getattr(net, "checkpoint_spec", None)
        spec = hook() if callable(hook) else None
        info["model"] = spec.name if spec is not None else type(net).__name__
        sensor = model_sensor(net)
        info["output_level"] = getattr(getattr(net, "config", None), "output_level", None)
    else:
        sensor = getattr(projection, "sensor", None)
    if sensor is not None:
        info["sensor"] = sensor if isinstance(sensor, str) else getattr(sensor, "name", str(sensor))
    return info


def sensor_warnings(fn: Any, scans: dict[str, Any]) -> list[str]:
    """Warnings for scans that do not fit the sensor a learned method projects them with: the
    elevations of most points outside the sensor's field of view, or less than half of the
    points kept by the projection. Each says the retained fraction and how to pass ``--sensor``."""
    import numpy as np
    import torch

    from ..sensors import list_sensors

    net = _network(fn)
    inner = getattr(fn, "method", fn)
    projection = getattr(net, "projection", None) if net is not None else getattr(inner, "projection", None)
    if projection is None or not hasattr(projection, "sensor"):
        return []
    sensor = projection.sensor
    out = []
    for what, points in scans.items():
        xyz = np.asarray(points)[:, :3].astype(np.float32)
        xyz = xyz[np.isfinite(xyz).all(1)]
        if len(xyz) == 0:
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            img = projection([torch.from_numpy(np.ascontiguousarray(xyz))])
        kept = img.stats[0].retained_fraction if img.stats else 1.0
        elev = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
        lo, hi = np.percentile(elev, [1, 99])
        outside = lo < sensor.fov_down - 2.0 or hi > sensor.fov_up + 2.0
        if kept < 0.5 or outside:
            others = ", ".join(n for n in list_sensors() if n != sensor.name)
            out.append(f"{what}: the scan does not fit the {sensor.name} sensor: {100 * kept:.1f} % of its points "
                       f"reach the network (elevations {lo:+.1f} to {hi:+.1f} deg, the sensor's {sensor.fov_down:+.1f} "
                       f"to {sensor.fov_up:+.1f} deg); pass its sensor with --sensor ({others})")
    return out


@app.command()
def register(
    source: str = typer.Argument(..., help="the source scan (any supported point format)"),
    target: str = typer.Argument(..., help="the target scan"),
    model: Optional[str] = typer.Option(None, "--model", help=MODEL_HELP),
    checkpoint: Optional[str] = typer.Option(None, "--checkpoint", help=CHECKPOINT_HELP),
    method: Optional[str] = typer.Option(None, "--method", help=METHOD_HELP),
    imports: List[str] = import_option(),
    sensor: Optional[str] = typer.Option(None, "--sensor", help="run a learned model with this sensor preset (hdl64, vlp16, ...)"),
    refine: str = typer.Option("none", "--refine", help=REFINE_HELP),
    as_json: bool = typer.Option(False, "--json", help='print {"transform": 4x4 rows, "seconds": s, "method": name, '
                                 '"confidence": 0..1, "accepted": bool, "model", "sensor", "output_level", "warnings": [...]}'),
) -> None:
    """Register SOURCE onto TARGET: print the 4x4 that maps source points into the target frame.

    Without --model / --checkpoint / --method the bundled RegFormer++ weights are used;
    --refine gicp polishes their estimate with GICP. The time is that of the registration
    alone (reading the files excluded). Every pose comes with a confidence in [0, 1] and
    whether it is accepted (docs/evaluation.md); a pose that is not accepted is printed with a
    warning on stderr (the exit status is 0 all the same). A scan that does not fit the
    model's sensor is named in a warning with the share of its points the network sees.

    Examples:

      lidarreg register 000001.bin 000000.bin

      lidarreg register 000010.bin 000000.bin --refine gicp

      lidarreg register a.pcd b.pcd --method gicp --json

      lidarreg register a.bin b.bin --checkpoint model.safetensors --sensor vlp16

      lidarreg register a.bin b.bin --import my_nets --checkpoint runs/my_net/model.safetensors
    """
    import numpy as np

    from ..evaluation.baselines import estimate

    src = read_scan(source, "source")
    tgt = read_scan(target, "target")
    fn = resolve_method(method, model, checkpoint, sensor, refine, imports)
    info = describe_method(fn)
    notes = sensor_warnings(fn, {"source": src, "target": tgt})
    with warnings.catch_warnings(record=True) as caught:  # said once, in the output, not as raw warnings
        warnings.simplefilter("always")
        t0 = time.perf_counter()
        e = estimate(fn, src, tgt)
        seconds = time.perf_counter() - t0
    for w in caught:
        msg = str(w.message)
        if msg not in notes and not (notes and "ring index" in msg):  # the sensor warning says more
            notes.append(msg)
    T = np.asarray(e.transform, dtype=np.float64)
    if not e.accepted:
        notes.append(f"the pose is not accepted: confidence {e.confidence:.3f} is below the threshold "
                     "(the scans may not overlap, or be farther apart than the method registers)")
    if as_json:
        echo_json({"transform": T.tolist(), "seconds": seconds, "method": fn.name, "confidence": e.confidence,
                   "accepted": e.accepted, **info, "warnings": notes})
        return
    what = ", ".join(f"{k} {v}" for k, v in info.items() if v is not None)
    typer.echo(f"# {fn.name}: {source} -> {target} (maps source points into the target frame)")
    typer.echo(f"# {what + '; ' if what else ''}confidence {e.confidence:.3f}, "
               f"{'accepted' if e.accepted else 'NOT accepted'}")
    for row in T:
        typer.echo(" ".join(f"{v: .9f}" for v in row))
    typer.echo(f"# time: {seconds * 1e3:.1f} ms")
    for note in notes:
        typer.echo(f"warning: {note}", err=True)
