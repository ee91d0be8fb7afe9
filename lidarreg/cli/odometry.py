"""``lidarreg odometry`` (register consecutive scans, write KITTI poses) and
``lidarreg odometry-eval`` (the KITTI devkit metric of a pose file)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import List, Optional

import typer

from ._app import UserError, app, echo_json, user_errors
from .register import CHECKPOINT_HELP, MODEL_HELP, REFINE_HELP, check_refine, import_option, resolve_method


def _open_sequence(path: str, sequence: Optional[str]):
    """A KITTIOdometry from a flat folder, ``ROOT --sequence XX``, or ``ROOT/sequences/XX``."""
    from ..data.datasets import KITTIOdometry
    from ..evaluation.harness import sequence_label

    p = Path(path)
    with user_errors("SEQUENCE"):
        if sequence is not None:
            if not (p / "sequences").is_dir():
                raise UserError(f"--sequence needs the KITTI root (with sequences/), but {p} has no sequences/ folder")
            return KITTIOdometry(p, sequence_label(sequence))
        if p.parent.name == "sequences" and (p / "velodyne").is_dir() and (p.parent.parent / "poses").is_dir():
            return KITTIOdometry(p.parent.parent, p.name)  # ROOT/sequences/09: its poses are ROOT/poses/09.txt
        if (p / "velodyne").is_dir():
            return KITTIOdometry(p)
        if (p / "sequences").is_dir():
            raise UserError(f"{p} is a KITTI root: name the sequence with --sequence")
        if not p.exists():
            raise FileNotFoundError(f"no such folder: {p}")
        raise FileNotFoundError(f"{p} is not a KITTI sequence (no velodyne/ folder)")


@app.command("odometry")
def odometry_command(
    sequence_path: str = typer.Argument(..., metavar="SEQUENCE",
                                        help="a KITTI sequence folder (velodyne/; calib.txt, poses.txt optional), "
                                             "ROOT/sequences/XX, or the KITTI root with --sequence"),
    out: str = typer.Option(..., "--out", help="the KITTI pose file to write (12 numbers per line)"),
    sequence: Optional[str] = typer.Option(None, "--sequence", help="sequence number when SEQUENCE is the KITTI root"),
    method: Optional[str] = typer.Option(None, "--method",
                                         help="kiss-icp (KISS-ICP's own pipeline), gicp, icp, gicp-multiscale, "
                                              "bev-search (the bundled network's search alone), 'pretrained', a model "
                                              "name or a checkpoint path (default: pretrained)"),
    model: Optional[str] = typer.Option(None, "--model", help=MODEL_HELP),
    checkpoint: Optional[str] = typer.Option(None, "--checkpoint", help=CHECKPOINT_HELP),
    imports: List[str] = import_option(),
    sensor: Optional[str] = typer.Option(None, "--sensor", help="run a learned model with this sensor preset"),
    refine: str = typer.Option("none", "--refine", help=REFINE_HELP + "; not with kiss-icp's own pipeline"),
    frame: str = typer.Option("auto", "--frame", help="auto (camera if calib.txt has Tr, as KITTI's ground truth), camera or lidar"),
    limit: Optional[int] = typer.Option(None, "--limit", min=2, help="only the first N scans"),
    plot: Optional[str] = typer.Option(None, "--plot", help="with ground truth: write the trajectory figure to this PNG"),
    as_json: bool = typer.Option(False, "--json", help="print a JSON summary"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar (stderr)"),
) -> None:
    """Register consecutive scans, chain the transforms and write the trajectory as KITTI poses.

    Poses start at the identity. They are written in the camera-0 frame when the sequence's
    calib.txt has Tr (P_cam = Tr P_lidar Tr^-1, like KITTI's ground-truth files, so the output
    can be compared with poses/XX.txt directly), else in the LiDAR frame. With ground truth
    in the sequence, the KITTI metric (t_rel %, r_rel deg/100 m) is printed as well.
    --refine gicp polishes every pairwise estimate with GICP started from it. Frames whose
    motion from the previous frame is not accepted by its confidence are named in a warning
    (--json: "not_accepted", the frame indices).

    Examples:

      lidarreg odometry kitti/sequences/09 --method kiss-icp --out 09.txt

      lidarreg odometry kitti --sequence 09 --checkpoint model.safetensors --out 09.txt

      lidarreg odometry kitti --sequence 09 --refine gicp --out 09.txt

      lidarreg odometry sim/00 --method gicp --out est.txt --plot traj.png --json
    """
    import numpy as np

    from ..evaluation.baselines import baseline_name
    from ..data.datasets import write_kitti_poses
    from ..evaluation.odometry import KissICPOdometry, PairwiseOdometry, kitti_odometry_error, lidar_to_camera_poses, run_odometry

    if frame not in ("auto", "camera", "lidar"):
        raise UserError(f"--frame: expected auto, camera or lidar, got {frame!r}")
    ds = _open_sequence(sequence_path, sequence)
    n = len(ds) if limit is None else min(limit, len(ds))
    if n < 2:
        raise UserError(f"{sequence_path}: {len(ds)} scan(s); odometry needs at least 2")
    Tr = getattr(ds, "Tr", None)
    if frame == "camera" and Tr is None:
        raise UserError(f"--frame camera needs calib.txt with a Tr line in {sequence_path}")
    to_camera = Tr is not None and frame in ("auto", "camera")
    if baseline_name(method) == "kiss-icp" and model is None and checkpoint is None:
        if sensor is not None:
            raise UserError("--sensor only applies to learned models")
        if check_refine(refine) is not None:
            raise UserError("--refine applies to pairwise methods, not to KISS-ICP's own odometry pipeline "
                            "(it registers each scan against its map): drop --refine or choose another --method")
        try:
            odo = KissICPOdometry()
        except ImportError as exc:
            raise UserError(str(exc)) from exc
    else:
        odo = PairwiseOdometry(resolve_method(method, model, checkpoint, sensor, refine, imports))

    def scans():
        from ..data.io import read_points

        for i in range(n):
            path = ds.paths[i]
            with user_errors():
                pts = read_points(path)
            if len(pts) == 0:
                raise UserError(f"{path}: the scan has no points")
            yield pts

    poses, secs = run_odometry(scans(), odo, total=n, progress=progress, desc=f"odometry {odo.name}")
    out_poses = lidar_to_camera_poses(poses, Tr) if to_camera else poses
    with user_errors("--out"):
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        write_kitti_poses(out, out_poses)
    rejected = [i for i, ok in enumerate(getattr(odo, "accepted", [])) if not ok]
    summary = {
        "frames": int(n),
        "method": odo.name,
        "out": out,
        "frame": "camera" if to_camera else "lidar",
        "ms_per_frame": float(np.mean(secs[1:]) * 1e3) if n > 1 else None,
        "not_accepted": rejected,
        "confidence_min": float(min(odo.confidences)) if getattr(odo, "confidences", None) else None,
    }
    gt = None
    if ds.poses is not None:
        gt = ds.camera_poses[:n] if to_camera else ds.poses[:n]
        res = kitti_odometry_error(gt, out_poses)
        summary.update({k: v for k, v in res.to_dict().items() if k in ("t_rel", "r_rel", "segments", "length_m", "ate")})
        if plot:
            from ..evaluation.plots import plot_trajectory

            plot_trajectory(gt, out_poses, plot, title=f"{odo.name}: {sequence_path}")
            summary["plot"] = plot
    elif plot:
        raise UserError("--plot needs ground-truth poses in the sequence (poses.txt / poses/XX.txt)")
    if as_json:
        echo_json(summary)
        return
    typer.echo(f"wrote {n} poses ({summary['frame']} frame) to {out}; {summary['ms_per_frame']:.1f} ms per frame")
    if rejected:
        shown = ", ".join(map(str, rejected[:20])) + (", ..." if len(rejected) > 20 else "")
        typer.echo(f"warning: the motion to {len(rejected)} frame(s) from the one before is not accepted by its "
                   f"confidence: {shown}", err=True)
    if gt is not None:
        typer.echo(res.format())
        if plot:
            typer.echo(f"trajectory: {plot}")


@app.command("odometry-eval")
def odometry_eval_command(
    gt: str = typer.Option(..., "--gt", help="ground-truth KITTI pose file (12 columns, or 13 with a frame index first)"),
    est: str = typer.Option(..., "--est", help="estimated KITTI pose file (12 or 13 columns)"),
    as_json: bool = typer.Option(False, "--json", help='print {"t_rel": %, "r_rel": deg/100 m, "segments": n, ...}'),
    plot: Optional[str] = typer.Option(None, "--plot", help="write the trajectory figure (top view, gt vs estimate) to this PNG"),
    align: str = typer.Option("none", "--align", help="none (the devkit) or scale (monocular estimates: sim(3) scale first)"),
) -> None:
    """The KITTI odometry metric of an estimated trajectory (the devkit's).

    t_rel (%) and r_rel (deg per 100 m) are averaged over all subsequences of 100, 200, ..., 800 m
    (along the ground truth) starting every 10 frames. A 13-column estimate is aligned to the
    ground truth by its frame indices; two 12-column files must have the same number of rows.

    Examples:

      lidarreg odometry-eval --gt poses/09.txt --est results/09.txt

      lidarreg odometry-eval --gt poses/10.txt --est 10.txt --json --plot traj10.png

      lidarreg odometry-eval --gt poses/09.txt --est mono_09.txt --align scale
    """
    from ..evaluation.odometry import kitti_odometry_error, load_trajectory_pair

    with user_errors():
        G, E, frames, missing = load_trajectory_pair(gt, est)
    if align not in ("none", "scale"):
        raise UserError(f"--align: expected none or scale, got {align!r}")
    res = kitti_odometry_error(G, E, missing_frames=missing, align=align)
    if plot:
        from ..evaluation.odometry import scale_aligned
        from ..evaluation.plots import plot_trajectory

        plot_trajectory(G, scale_aligned(G, E)[0] if align == "scale" else E, plot, title=Path(est).name)
    if as_json:
        out = res.to_dict()
        if plot:
            out["plot"] = plot
        echo_json(out)
        return
    typer.echo(res.format())
    if math.isnan(res.t_rel):
        typer.echo("warning: no segment of 100 m or more: t_rel and r_rel are undefined", err=True)
    if plot:
        typer.echo(f"trajectory: {plot}")
