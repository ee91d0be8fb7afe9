"""``lidarreg info``: version, sensors and compiled kernels."""

from __future__ import annotations

import typer

from ._app import app, echo_json


@app.command()
def info(as_json: bool = typer.Option(False, "--json", help="print machine-readable JSON")) -> None:
    """Show the version, the sensor presets and which compiled kernels are available.

    Example: lidarreg info --json
    """
    import lidarreg
    import lidarreg_ops

    for kind in ("cpu", "cuda"):
        lidarreg_ops.ensure_loaded(kind)
    data = {"version": lidarreg.__version__, "sensors": lidarreg.list_sensors(), "ops": lidarreg_ops.extension_status()}
    if as_json:
        echo_json(data)
    else:
        typer.echo("\n".join(f"{k}: {v}" for k, v in data.items()))
