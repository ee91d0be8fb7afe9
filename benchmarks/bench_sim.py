"""Speed and realism of the LiDAR simulator (lidarreg.data.sim).

For every sensor asked for: the median time of one scan (ray casting, traffic, shading,
noise; the blocks of the city are built once and cached, as in a sequence), the points per
scan, the rings that :func:`lidarreg.recover_rings` finds and the fraction of the points
that ``RangeProjection`` keeps -- next to the same numbers for the real KITTI scans of
../shared/data when the sensor is hdl64. The machine load (1-minute load average) is
printed: the timings are only comparable on a quiet machine.

With ``--gicp N``: small_gicp GICP (0.25 m voxels, identity initial guess) between N
consecutive frames of four drives, against the true relative poses.

Usage::

    python benchmarks/bench_sim.py                 # hdl64, 9 scans
    python benchmarks/bench_sim.py --sensor all --scans 5
    python benchmarks/bench_sim.py --gicp 10
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import lidarreg  # noqa: E402
from lidarreg.data.sim import LIDAR_MODELS, Simulator  # noqa: E402

DATA = ROOT.parent / "shared" / "data"


def _stats(points: np.ndarray, sensor: str, lasers: int) -> tuple[int, float]:
    xyz = torch.from_numpy(np.ascontiguousarray(points[:, :3]))
    rings = int(lidarreg.recover_rings(xyz, max_rings=lasers).max()) + 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        img = lidarreg.RangeProjection(sensor)(torch.from_numpy(points))
    return rings, img.stats[0].retained_fraction


def bench(sensor: str, scans: int, seed: int, start: int) -> dict:
    sim = Simulator(sensor, seed=seed)
    traj = sim.trajectory(start + scans + 2)
    sim.scan(start, traj)  # build the blocks of the city around the start (cached afterwards)
    sim.scan(start + 1, traj)
    times, counts, rings, kept, dyn = [], [], [], [], []
    for k in range(start, start + scans):
        t0 = time.perf_counter()
        s = sim.scan(k, traj)
        times.append(time.perf_counter() - t0)
        counts.append(len(s))
        dyn.append(float(s.dynamic.mean()))
        r, f = _stats(s.points, sim.model.sensor, sim.model.lasers)
        rings.append(r)
        kept.append(f)
    return {
        "sensor": sensor,
        "rays": sim.model.lasers * sim.model.columns,
        "median_s": statistics.median(times),
        "min_s": min(times),
        "points": int(statistics.median(counts)),
        "rings": f"{min(rings)}-{max(rings)}",
        "retained": statistics.median(kept),
        "dynamic": statistics.median(dyn),
    }


def kitti_reference() -> dict | None:
    files = sorted((DATA / "kitti_hdl64_6frames").glob("*.bin"))
    if not files:
        return None
    counts, rings, kept = [], [], []
    for f in files:
        p = np.fromfile(f, dtype=np.float32).reshape(-1, 4)
        counts.append(len(p))
        r, k = _stats(p, "hdl64", 64)
        rings.append(r)
        kept.append(k)
    return {"sensor": "KITTI (real)", "rays": None, "median_s": None, "min_s": None,
            "points": int(statistics.median(counts)), "rings": f"{min(rings)}-{max(rings)}",
            "retained": statistics.median(kept), "dynamic": None}


def gicp(pairs: int, seeds=(0, 1, 2, 3), start: int = 30) -> None:
    import small_gicp

    te, re, moved = [], [], []
    for seed in seeds:
        scans = list(Simulator("hdl64", seed=seed).scans(pairs + 1, start))
        for src, tgt in zip(scans[:-1], scans[1:]):
            T = np.linalg.inv(tgt.pose) @ src.pose
            res = small_gicp.align(tgt.points[:, :3].astype(np.float64), src.points[:, :3].astype(np.float64),
                                   np.eye(4), downsampling_resolution=0.25, max_correspondence_distance=1.0,
                                   num_threads=2, max_iterations=50)
            E = np.linalg.inv(T) @ res.T_target_source
            te.append(float(np.linalg.norm(E[:3, 3])))
            re.append(float(np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)))))
            moved.append(float(np.linalg.norm(T[:3, 3])))
    print(f"\nGICP on {len(te)} consecutive hdl64 pairs (seeds {list(seeds)}, frames {start}..{start + pairs}; "
          f"motion {min(moved):.2f}-{max(moved):.2f} m per frame):")
    print(f"translation error: median {100 * statistics.median(te):.2f} cm, max {100 * max(te):.2f} cm; "
          f"rotation error: median {statistics.median(re):.3f} deg, max {max(re):.3f} deg")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sensor", default="hdl64", help="a preset or 'all'")
    ap.add_argument("--scans", type=int, default=9)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--start", type=int, default=40, help="first frame timed")
    ap.add_argument("--gicp", type=int, default=0, metavar="N", help="also run GICP on N pairs per drive")
    args = ap.parse_args()
    sensors = sorted(LIDAR_MODELS) if args.sensor == "all" else [args.sensor]
    print(f"torch threads: {torch.get_num_threads()}, cpus: {os.cpu_count()}, "
          f"load average before: {os.getloadavg()[0]:.2f}")
    rows = [bench(s, args.scans, args.seed, args.start) for s in sensors]
    if "hdl64" in sensors:
        ref = kitti_reference()
        if ref:
            rows.append(ref)
    print(f"load average after: {os.getloadavg()[0]:.2f}\n")
    print("| sensor | rays | median scan time | fastest | points | rings recovered | kept by RangeProjection "
          "| dynamic points |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        fmt = lambda v, f: "-" if v is None else format(v, f)  # noqa: E731
        pct = lambda v: "-" if v is None else f"{100 * v:.1f}%"  # noqa: E731
        print(f"| {r['sensor']} | {fmt(r['rays'], ',')} | {fmt(r['median_s'], '.3f')} s | {fmt(r['min_s'], '.3f')} s "
              f"| {r['points']:,} | {r['rings']} | {100 * r['retained']:.1f}% | "
              f"{pct(r['dynamic'])} |")
    if args.gicp:
        gicp(args.gicp)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
