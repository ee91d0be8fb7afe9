"""``lidarreg eval``: score a method on the pairs of a protocol or a published list."""

from __future__ import annotations

from typing import List, Optional

import typer

from ._app import UserError, app, echo_json, user_errors
from .register import CHECKPOINT_HELP, METHOD_HELP, REFINE_HELP, import_option, resolve_method


def _sequences(value: Optional[str]) -> Optional[list[str]]:
    if value is None:
        return None
    out = [s.strip() for s in value.split(",") if s.strip()]
    if not out:
        raise UserError("--sequence: expected one or more labels, e.g. 08 or 08,09,10")
    return out


@app.command("eval")
def eval_command(
    data: str = typer.Option(..., "--data", help="a KITTI sequence folder (velodyne/, poses.txt, calib.txt; "
                             "what `lidarreg simulate` writes) or the KITTI odometry root (sequences/, poses/)"),
    protocol: str = typer.Option("frame-gap:10", "--protocol",
                                 help="frame-gap:K, min-distance:D, consecutive, or list:FILE (HRegNet .txt, GeoTransformer .pkl)"),
    method: Optional[str] = typer.Option(None, "--method", help=METHOD_HELP + " (default: pretrained)"),
    checkpoint: Optional[str] = typer.Option(None, "--checkpoint", help=CHECKPOINT_HELP),
    imports: List[str] = import_option(),
    sensor: Optional[str] = typer.Option(None, "--sensor", help="run a learned model with this sensor preset"),
    refine: str = typer.Option("none", "--refine", help=REFINE_HELP),
    sequence: Optional[str] = typer.Option(None, "--sequence",
                                           help="sequence(s) of a KITTI root, comma-separated (08,09,10); with a list, only these"),
    rte: float = typer.Option(2.0, "--rte", help="success needs RTE below this (m)"),
    rre: float = typer.Option(5.0, "--rre", help="success needs RRE below this (degrees)"),
    limit: Optional[int] = typer.Option(None, "--limit", min=1, help="only the first N pairs"),
    warmup: int = typer.Option(1, "--warmup", min=0, help="untimed calls on the first pair before timing"),
    plot: Optional[str] = typer.Option(None, "--plot", help="write the recall-vs-threshold curves (RTE, RRE) to this PNG"),
    per_pair: Optional[str] = typer.Option(None, "--per-pair", help="write one CSV row per pair to this file"),
    as_json: bool = typer.Option(False, "--json", help="print the results as JSON"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar (stderr)"),
) -> None:
    """Evaluate a registration method: RTE, RRE and registration recall (RR) on KITTI-format data.

    RR is the fraction of all pairs with RTE < --rte and RRE < --rre. Means and standard
    deviations are reported over the successful pairs and over all pairs, per sequence too.
    Every method starts from the identity; the time is that of the method alone (ms per pair),
    with --refine gicp that of the method and its GICP polish together.

    Examples:

      lidarreg eval --data sim/00 --protocol frame-gap:10 --method gicp

      lidarreg eval --data sim/00 --protocol frame-gap:10 --refine gicp

      lidarreg eval --data kitti --sequence 08,09,10 --protocol frame-gap:10 --checkpoint model.safetensors

      lidarreg eval --data kitti --protocol list:geotransformer_kitti_test.pkl --method icp --json

      lidarreg eval --data sim/00 --protocol min-distance:10 --plot recall.png

      lidarreg eval --data sim/00 --import my_nets --checkpoint runs/my_net/model.safetensors
    """
    from ..evaluation.harness import DataError, evaluate, open_kitti, parse_protocol

    if not (rte > 0 and rre > 0):
        raise UserError(f"--rte and --rre must be positive, got {rte} and {rre}")
    seqs = _sequences(sequence)
    with user_errors("--protocol"):
        pairs = parse_protocol(protocol)
    if seqs is None and isinstance(pairs, list):
        from pathlib import Path

        if (Path(data) / "sequences").is_dir():  # a KITTI root: the list says which sequences
            from ..evaluation.harness import sequence_label

            seqs = sorted({sequence_label(p.metadata["sequence"]) for p in pairs if p.metadata.get("sequence") is not None})
    with user_errors("--data"):
        datasets = open_kitti(data, seqs)
    fn = resolve_method(method, None, checkpoint, sensor, refine, imports)
    try:
        result = evaluate(datasets, pairs, fn, rte_threshold=rte, rre_threshold=rre,
                          sequences=seqs if isinstance(pairs, list) else None, limit=limit, progress=progress, warmup=warmup)
    except DataError as exc:  # the data's fault; anything else the method raises is a bug: traceback
        raise UserError(str(exc)) from exc
    if plot:
        from ..evaluation.plots import plot_recall_curves

        plot_recall_curves({result.method: (result.rte, result.rre)}, plot, rte_threshold=rte, rre_threshold=rre,
                           title=f"{result.method}: {result.protocol}")
    if per_pair:
        result.write_csv(per_pair)
    if as_json:
        out = result.to_dict()
        if plot:
            out["plot"] = plot
        echo_json(out)
    else:
        typer.echo(result.format())
        if plot:
            typer.echo(f"recall curves: {plot}")
        if per_pair:
            typer.echo(f"per-pair rows: {per_pair}")
