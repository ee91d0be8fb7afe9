"""Speed of RegFormer++ against small_gicp GICP on a real KITTI pair, measured in one run.

Prints, for ``regformer_pp_kitti`` (eval mode, no grad) on
``../shared/data/kitti_hdl64_6frames/000000.bin`` -> ``000005.bin``:

* the median forward time (projection included), and its breakdown by stage;
* the median time of ``small_gicp.align`` (GICP, 0.25 m downsampling, 2 threads);
* their ratio (bar: <= 4);
* the peak memory of one forward, and the parameter count;
* the forward time at a custom 128 x 3584 sensor against 64 x 1792 (bar: <= 5 for 4x pixels);
* ``register()`` of the bundled weights end to end (projection included) against GICP on the
  pair 000005 -> 000000, alternated run by run: the medians and their ratio (bar: <= 1.0), and KISS-ICP's
  registration of the pair (:class:`lidarreg.evaluation.baselines.KissICPRegistration`, the
  target as its voxel map) in the same alternation when kiss-icp is installed.

On a GPU (``--device cuda``): CUDA-synchronised timing after warm-up, fp32 and bf16.

The process first lets malloc keep freed memory (:func:`lidarreg.runtime.keep_freed_memory`)
and, before torch loads, sets how idle OpenMP threads wait (:func:`lidarreg.runtime.openmp_wait`,
``--wait``, default ``auto``: spin where the CPUs are idle, wait passively where another
process keeps them busy), as the ``lidarreg`` commands other than ``train`` do (unless the
environment sets it); GICP runs in the same process, so both sides have them. The first line
printed gives the setting taken. ``--plain``
leaves malloc as it is; ``--wait default`` leaves OpenMP to its defaults.

Usage::

    python benchmarks/bench_model.py [--repeat 7] [--threads 2] [--device cpu|cuda] [--plain]
        [--wait auto|spin|brief|passive|default] [--json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lidarreg.runtime import OPENMP_POLICIES, openmp_wait  # noqa: E402  (does not load torch)

WAITS = (*OPENMP_POLICIES, "default")
WAIT = "auto"  # as the lidarreg commands other than train


def _early_wait() -> str:
    """``--wait``, set before torch loads (the OpenMP runtime reads it once, when it loads)."""
    ap = argparse.ArgumentParser(add_help=False)
    ap.add_argument("--wait", default=WAIT, choices=WAITS)
    wait = ap.parse_known_args()[0].wait
    if wait != "default":
        openmp_wait(wait)
    return wait


_early_wait()

import numpy as np  # noqa: E402
import torch  # noqa: E402

import lidarreg  # noqa: E402
import recipes  # noqa: E402
from lidarreg.runtime import keep_freed_memory  # noqa: E402

from _common import kitti_scan, median_ms, peak_memory_mib  # noqa: E402


def gicp_ms(source: np.ndarray, target: np.ndarray, repeat: int, threads: int) -> tuple[float, np.ndarray]:
    import small_gicp

    src = source[:, :3].astype(np.float64)
    tgt = target[:, :3].astype(np.float64)

    def run():
        return small_gicp.align(tgt, src, registration_type="GICP", downsampling_resolution=0.25,
                                num_threads=threads)

    ms = median_ms(run, torch.device("cpu"), repeat=repeat)
    return ms, run().T_target_source


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--plain", action="store_true",
                    help="leave malloc as it is (the lidarreg commands keep freed memory, lidarreg.runtime)")
    ap.add_argument("--wait", default=WAIT, choices=WAITS,
                    help="how idle OpenMP threads wait (lidarreg.runtime.openmp_wait; default: as the commands)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    kept = False if args.plain else keep_freed_memory()  # for both sides: GICP runs in this process too
    device = torch.device(args.device)
    src, tgt = kitti_scan(0), kitti_scan(5)
    res: dict = {"device": str(device), "threads": args.threads, "torch": torch.__version__,
                 "keeps_freed_memory": kept, "openmp_wait": args.wait,
                 "openmp_env": {k: os.environ.get(k) for k in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}}

    model = recipes.create_model("regformer_pp_kitti").to(device).eval()
    res["parameters"] = model.num_parameters()

    def fwd(m=model, a=src, b=tgt):
        with torch.no_grad():
            return m([a], [b])

    res["forward_ms"] = median_ms(fwd, device, repeat=args.repeat)
    res["forward_peak_mib"] = peak_memory_mib(fwd, device)
    with torch.no_grad():
        T_net = fwd().transform[0].double().cpu().numpy()

    if device.type == "cuda":
        def fwd_bf16():
            with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16):
                return model([src], [tgt])

        res["forward_bf16_ms"] = median_ms(fwd_bf16, device, repeat=args.repeat)
        res["gpu"] = torch.cuda.get_device_name(device)

    res["gicp_ms"], T_gicp = gicp_ms(src, tgt, args.repeat, args.threads)
    res["ratio_to_gicp"] = res["forward_ms"] / res["gicp_ms"]

    # scaling: a 128 x 3584 sensor (4x the pixels) on the same points
    big = dataclasses.replace(lidarreg.get_sensor("hdl64"), height=128, width=3584, rows="elevation", name="hdl64x2")
    model_big = recipes.create_model("regformer_pp_kitti", sensor=big).to(device).eval()
    model_big.load_state_dict(model.state_dict())
    small = recipes.create_model("regformer_pp_kitti", rows="elevation").to(device).eval()
    small.load_state_dict(model.state_dict())
    res["forward_64x1792_elevation_ms"] = median_ms(lambda: fwd(small), device, repeat=args.repeat)
    res["forward_128x3584_ms"] = median_ms(lambda: fwd(model_big), device, repeat=args.repeat)
    res["scaling_ratio"] = res["forward_128x3584_ms"] / res["forward_64x1792_elevation_ms"]
    # the bundled network's register() against GICP, alternated (what a user compares)
    if device.type == "cpu":
        import small_gicp

        src, tgt = tgt, src  # the pair 000005 -> 000000
        src64, tgt64 = src[:, :3].astype(np.float64), tgt[:, :3].astype(np.float64)
        bundled = recipes.load_pretrained().eval()
        bundled.register(src, tgt)
        kiss = None
        try:
            from lidarreg.evaluation.baselines import KissICPRegistration

            kiss = KissICPRegistration(num_threads=args.threads)
            kiss(src64, tgt64)
        except ImportError as err:
            print(f"KISS-ICP not timed: {err}", file=sys.stderr)
        t_net, t_gicp, t_kiss = [], [], []
        for _ in range(max(args.repeat, 5)):
            t0 = time.perf_counter()
            bundled.register(src, tgt)
            t_net.append(1e3 * (time.perf_counter() - t0))
            t0 = time.perf_counter()
            small_gicp.align(tgt64, src64, registration_type="GICP", downsampling_resolution=0.25,
                             num_threads=args.threads)
            t_gicp.append(1e3 * (time.perf_counter() - t0))
            if kiss is not None:
                t0 = time.perf_counter()
                kiss(src64, tgt64)
                t_kiss.append(1e3 * (time.perf_counter() - t0))
        res["bundled_register_ms"] = statistics.median(t_net)
        res["bundled_gicp_ms"] = statistics.median(t_gicp)
        res["bundled_ratio_to_gicp"] = res["bundled_register_ms"] / res["bundled_gicp_ms"]
        if t_kiss:
            res["bundled_kiss_icp_ms"] = statistics.median(t_kiss)
            res["bundled_ratio_to_kiss_icp"] = res["bundled_register_ms"] / res["bundled_kiss_icp_ms"]
        res["bundled_output_level"] = bundled.config.output_level
    res["translation_gicp"] = T_gicp[:3, 3].round(3).tolist()
    res["translation_net_untrained"] = T_net[:3, 3].round(3).tolist()

    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"device {device} {res.get('gpu', '')}, torch {torch.__version__}, {args.threads} threads, "
          f"malloc {'keeps freed memory' if kept else 'unchanged'}, OpenMP wait "
          + (" ".join(f"{k}={v}" for k, v in res["openmp_env"].items() if v is not None) or "default"))
    print(f"regformer_pp_kitti: {res['parameters']:,} parameters")
    print(f"forward (64x1792, ring rows)     {res['forward_ms']:9.1f} ms   peak {res['forward_peak_mib'] or 0:.0f} MiB")
    if "forward_bf16_ms" in res:
        print(f"forward bf16                     {res['forward_bf16_ms']:9.1f} ms")
    print(f"small_gicp GICP (0.25 m)         {res['gicp_ms']:9.1f} ms")
    print(f"ratio forward / GICP             {res['ratio_to_gicp']:9.2f}   (bar <= 4)")
    print(f"forward 64x1792 (elevation rows) {res['forward_64x1792_elevation_ms']:9.1f} ms")
    print(f"forward 128x3584                 {res['forward_128x3584_ms']:9.1f} ms")
    print(f"scaling ratio (4x pixels)        {res['scaling_ratio']:9.2f}   (bar <= 5)")
    if "bundled_register_ms" in res:
        print(f"bundled register() (output level {res['bundled_output_level']}) {res['bundled_register_ms']:7.1f} ms   "
              f"GICP alternated {res['bundled_gicp_ms']:.1f} ms   ratio {res['bundled_ratio_to_gicp']:.2f}   (bar <= 1.0)")
    if "bundled_kiss_icp_ms" in res:
        print(f"KISS-ICP (pair: target as the map, {args.threads} threads) alternated with them "
              f"{res['bundled_kiss_icp_ms']:.1f} ms   ratio register / KISS-ICP {res['bundled_ratio_to_kiss_icp']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
