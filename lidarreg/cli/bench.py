"""``lidarreg bench``: time a learned model against GICP on one pair, side by side."""

from __future__ import annotations

import statistics
import time
from typing import List, Optional

import typer

from ._app import app, echo_json
from .register import CHECKPOINT_HELP, METHOD_HELP, import_option, read_scan, resolve_method


def _median_ms(fn, repeat: int) -> float:
    fn()  # warm-up: kernel loading, caches
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


@app.command()
def bench(
    source: Optional[str] = typer.Argument(None, help="source scan (default: a simulated HDL-64 pair)"),
    target: Optional[str] = typer.Argument(None, help="target scan"),
    method: Optional[str] = typer.Option(None, "--method", help=METHOD_HELP),
    checkpoint: Optional[str] = typer.Option(None, "--checkpoint", help=CHECKPOINT_HELP),
    imports: List[str] = import_option(),
    repeat: int = typer.Option(7, "--repeat", min=1, help="timed runs (the median is reported)"),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, help="torch and GICP threads"),
    as_json: bool = typer.Option(False, "--json", help="print machine-readable JSON"),
) -> None:
    """Median time per pair of a registration method and of small_gicp GICP, and their ratio.

    Without files, a simulated HDL-64 pair 10 frames apart is used. The full benchmarks
    (kernels vs references, scaling, peak memory) are the scripts in benchmarks/.

    Examples:

      lidarreg bench 000000.bin 000005.bin

      lidarreg bench --checkpoint runs/my_net/model.safetensors --import my_nets
    """
    import torch

    from ..evaluation.baselines import make_baseline

    if threads:
        torch.set_num_threads(threads)
    if (source is None) != (target is None):
        raise typer.BadParameter("give both SOURCE and TARGET, or neither")
    if source is None:
        from ..data.sim import Simulator

        scans = Simulator("hdl64", seed=1000).sequence(11)
        src, tgt, label = scans[0][0], scans[10][0], "simulated HDL-64 pair, 10 frames apart"
    else:
        src, tgt, label = read_scan(source, "SOURCE"), read_scan(target, "TARGET"), f"{source} -> {target}"
    learned = resolve_method(method, checkpoint=checkpoint, imports=imports)
    gicp = make_baseline("gicp", num_threads=threads or torch.get_num_threads())
    ms = _median_ms(lambda: learned(src, tgt), repeat)
    ms_gicp = _median_ms(lambda: gicp(src, tgt), repeat)
    row = {"pair": label, "points": [int(len(src)), int(len(tgt))], "method_ms": ms, "gicp_ms": ms_gicp,
           "ratio": ms / ms_gicp, "threads": torch.get_num_threads()}
    if as_json:
        echo_json(row)
        return
    typer.echo(f"{label} ({len(src):,} and {len(tgt):,} points), {row['threads']} threads, median of {repeat}")
    typer.echo(f"method  {ms:9.1f} ms\nGICP    {ms_gicp:9.1f} ms\nratio   {row['ratio']:9.2f}")
