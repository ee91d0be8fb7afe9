"""``lidarreg simulate``: write a simulated drive as a KITTI sequence."""

from __future__ import annotations

import typer

from ._app import app


@app.command()
def simulate(
    out: str = typer.Option(..., "--out", help="output folder: velodyne/*.bin, poses.txt, calib.txt, times.txt"),
    sensor: str = typer.Option("hdl64", "--sensor", help="hdl64, hdl32, av2, vlp16, os1-64 or os1-128"),
    frames: int = typer.Option(100, "--frames", min=1, help="number of frames (10 Hz)"),
    seed: int = typer.Option(0, "--seed", help="seed of the city, the drive and the sensor noise"),
    start: int = typer.Option(0, "--start", min=0, help="first frame of the drive to write"),
    static: bool = typer.Option(False, "--static", help="no moving cars and pedestrians"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar"),
) -> None:
    """Simulate a LiDAR drive through a procedural city; write it as a KITTI sequence.

    The same seed always writes the same bytes. Poses are KITTI camera-0 poses
    (P_cam = Tr P_lidar Tr^-1 with KITTI's velodyne-to-camera Tr from calib.txt).

    Example: lidarreg simulate --sensor hdl64 --frames 100 --seed 0 --out sim/00
    """
    from tqdm import tqdm

    from ..data.sim import Simulator, write_kitti_sequence

    try:
        sim = Simulator(sensor, seed=seed, dynamic=not static)
    except (ValueError, TypeError) as exc:
        raise typer.BadParameter(str(exc), param_hint="--sensor") from None
    scans = sim.scans(frames, start)
    bar = tqdm(scans, total=frames, unit="scan", desc=f"simulate {sim.model.name}", disable=not progress)
    times = sim.trajectory(start + frames).times[start:]
    counts: list[int] = []

    def frames_iter():
        for scan in bar:
            counts.append(len(scan))
            yield scan.points, scan.pose

    n = write_kitti_sequence(out, frames_iter(), times=times)
    typer.echo(f"wrote {n} frames to {out} ({int(sum(counts) / max(n, 1)):,} points per scan on average)")
