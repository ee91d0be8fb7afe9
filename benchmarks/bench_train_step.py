"""Time of one training step, this checkout against an earlier commit, measured in one run.

A step is what the trainer does for a batch: forward of ``regformer_pp_kitti`` (64 x 1792)
on a batch of 4 real KITTI pairs (../shared/data/kitti_hdl64_6frames, scans 1-4 each
registered to scan 0, projection included), the multi-level loss, backward and an Adam
update. The baseline commit is exported with ``git archive`` into a temporary folder and
both trees run the same child process (this file with ``--child``), alternating
``--rounds`` times so that a change in the machine's load hits both alike; every child times
``--steps`` steps after one warm-up step. Prints the median step time of each tree and their
ratio (the bar of the issue "CPU speed": <= 0.5 against commit e544fe1).

Each child sets up its process as that tree's trainer does: a tree with
``lidarreg.runtime.keep_freed_memory`` (the trainer's ``runtime.keep_freed_memory``, on by
default) calls it, an older tree runs without it. ``--plain`` leaves it off in both (the
code's own speed).

Usage::

    python benchmarks/bench_train_step.py [--baseline e544fe1] [--rounds 3] [--steps 3]
        [--threads 2] [--batch 4] [--plain] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

from _common import ROOT, kitti_scan


def child(args: argparse.Namespace) -> None:
    """Time training steps of the ``lidarreg`` / ``recipes`` found first on sys.path."""
    import torch

    torch.set_num_threads(args.threads)
    import recipes

    import lidarreg

    kept = False
    # only the tree's own module (an editable install of another checkout could answer the import)
    if not args.plain and (Path(lidarreg.__file__).parent / "runtime.py").is_file():
        from lidarreg.runtime import keep_freed_memory

        kept = keep_freed_memory()

    scans = [kitti_scan(i) for i in range(args.batch + 1)]
    src = [torch.from_numpy(scans[i + 1][:, :3].copy()) for i in range(args.batch)]
    tgt = [torch.from_numpy(scans[0][:, :3].copy()) for _ in range(args.batch)]
    T = torch.eye(4).expand(args.batch, 4, 4).clone()  # the timing does not depend on the target pose
    torch.manual_seed(0)
    model = recipes.create_model("regformer_pp_kitti").train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        loss = model.loss(model(src, tgt), T)
        total = loss.total if hasattr(loss, "total") else loss[0]
        total.backward()
        opt.step()

    step()  # warm-up: kernels loaded, caches warm
    times = []
    for _ in range(args.steps):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    print(json.dumps({"times": times, "keeps_freed_memory": kept,
                      "recipes": str(Path(recipes.__file__).resolve().parent)}))


def run_child(tree: Path, args: argparse.Namespace) -> tuple[list[float], bool]:
    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS=str(args.threads))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--steps", str(args.steps),
           "--threads", str(args.threads), "--batch", str(args.batch)] + (["--plain"] if args.plain else [])
    out = subprocess.run(cmd, env=env, cwd=tempfile.gettempdir(), capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise SystemExit(f"the step timing of {tree} failed:\n{out.stderr[-3000:]}")
    rec = json.loads(out.stdout.strip().splitlines()[-1])
    if Path(rec["recipes"]).parent != tree.resolve():
        raise SystemExit(f"the child imported {rec['recipes']} instead of the tree {tree}")
    return rec["times"], rec["keeps_freed_memory"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default="e544fe1", help="the commit to compare with")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--plain", action="store_true",
                    help="do not keep freed memory in either tree (the code's own speed)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args)
    kitti_scan(0)  # exits with a clear message when the data is missing
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "baseline"
        base.mkdir()
        archive = Path(tmp) / "baseline.tar"
        subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", "-o", str(archive), args.baseline], check=True)
        with tarfile.open(archive) as tar:
            tar.extractall(base, filter="data")
        current, baseline = [], []
        for _ in range(args.rounds):
            times, kept_current = run_child(ROOT, args)
            current += times
            times, kept_baseline = run_child(base, args)
            baseline += times
    res = {
        "baseline": args.baseline,
        "current_s": statistics.median(current),
        "baseline_s": statistics.median(baseline),
        "steps_each": len(current),
        "threads": args.threads,
        "batch": args.batch,
        "current_keeps_freed_memory": kept_current,
        "baseline_keeps_freed_memory": kept_baseline,
    }
    res["ratio"] = res["current_s"] / res["baseline_s"]
    if args.json:
        print(json.dumps(res, indent=2))
        return
    print(f"training step, regformer_pp_kitti 64 x 1792, batch {args.batch} real KITTI pairs, {args.threads} threads; "
          f"medians of {len(current)} steps each, alternated over {args.rounds} rounds")
    note = {True: "  (keeps freed memory, as its trainer)", False: ""}
    print(f"  this checkout       {res['current_s']:.2f} s{note[kept_current]}")
    print(f"  commit {args.baseline:<12} {res['baseline_s']:.2f} s{note[kept_baseline]}")
    print(f"  ratio               {res['ratio']:.2f}  (bar: <= 0.5)")


if __name__ == "__main__":
    main()
