"""Render docs/img/sim_vs_kitti.png: a simulated HDL-64 scan next to a real KITTI scan.

Top: bird's-eye views (80 m x 80 m around the sensor, coloured by height); below: the
64 x 1792 range images of ``RangeProjection("hdl64")`` (ring rows, coloured by range).
Uses only numpy and Pillow.

Usage::

    python docs/make_figures.py [--seed 3] [--frame 40] [--kitti 000000]
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import lidarreg  # noqa: E402
from lidarreg.data.sim import Simulator  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
OUT = ROOT / "docs" / "img" / "sim_vs_kitti.png"

# a perceptually ordered palette (dark blue -> cyan -> green -> yellow -> red)
_PALETTE = np.array([[48, 18, 59], [65, 105, 225], [30, 190, 230], [60, 220, 120], [200, 230, 40],
                     [250, 160, 30], [220, 40, 20]], dtype=np.float64)


def colormap(v: np.ndarray) -> np.ndarray:
    """(N,) values in [0, 1] -> (N, 3) uint8 colours."""
    x = np.clip(v, 0.0, 1.0) * (len(_PALETTE) - 1)
    i = np.minimum(x.astype(int), len(_PALETTE) - 2)
    f = (x - i)[:, None]
    return (_PALETTE[i] * (1 - f) + _PALETTE[i + 1] * f).astype(np.uint8)


def bev(points: np.ndarray, size: int = 440, half: float = 40.0) -> Image.Image:
    img = np.zeros((size, size, 3), dtype=np.uint8)
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    u = ((x + half) / (2 * half) * size).astype(int)  # forward is to the right
    v = ((half - y) / (2 * half) * size).astype(int)
    ok = (u >= 0) & (u < size) & (v >= 0) & (v < size)
    order = np.argsort(z[ok])  # higher points drawn last
    img[v[ok][order], u[ok][order]] = colormap((z[ok][order] + 2.0) / 8.0)
    return Image.fromarray(img)


def range_image(points: np.ndarray, width: int = 896) -> Image.Image:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ri = lidarreg.RangeProjection("hdl64")(torch.from_numpy(np.ascontiguousarray(points)))
    xyz = ri.xyz[0].numpy()
    rng = np.linalg.norm(xyz, axis=-1)
    valid = ri.mask[0].numpy()
    H, W = rng.shape
    step = W // width
    r = np.where(valid, rng, np.inf).reshape(H, width, step).min(-1)  # nearest of each pair of columns
    ok = np.isfinite(r)
    img = np.zeros((H, width, 3), dtype=np.uint8)
    img[ok] = colormap(np.log(np.maximum(r[ok], 1.0)) / np.log(80.0))
    return Image.fromarray(np.repeat(img, 2, axis=0))  # two pixels per row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--frame", type=int, default=40)
    ap.add_argument("--kitti", default="000000")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    kitti_file = DATA / "kitti_hdl64_6frames" / f"{args.kitti}.bin"
    if not kitti_file.exists():
        raise SystemExit(f"real KITTI scan not found: {kitti_file}")
    real = np.fromfile(kitti_file, dtype=np.float32).reshape(-1, 4)
    sim = Simulator("hdl64", seed=args.seed).scan(args.frame).points

    pad, title = 10, 18
    b_sim, b_real = bev(sim), bev(real)
    r_sim, r_real = range_image(sim), range_image(real)
    width = max(2 * b_sim.width + 3 * pad, r_sim.width + 2 * pad)
    height = title + b_sim.height + 2 * (title + r_sim.height) + 4 * pad
    canvas = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    x_real = 2 * pad + b_sim.width
    draw.text((pad, 4), f"simulated: lidarreg.data.sim hdl64, seed {args.seed}, frame {args.frame} "
              f"({len(sim):,} points)", fill=(0, 0, 0))
    draw.text((x_real, 4), f"real: KITTI {args.kitti}.bin ({len(real):,} points)", fill=(0, 0, 0))
    canvas.paste(b_sim, (pad, title))
    canvas.paste(b_real, (x_real, title))
    y = title + b_sim.height + pad
    for name, img in (("simulated", r_sim), ("real KITTI", r_real)):
        draw.text((pad, y + 2), f"{name}: RangeProjection('hdl64') 64 x 1792 range image (ring rows, "
                  "nearest of every 2 columns shown)", fill=(0, 0, 0))
        canvas.paste(img, (pad, y + title))
        y += title + img.height + pad
    draw.text((pad, height - 14), "bird's-eye views: 80 m x 80 m, forward to the right, colour = height; "
              "range images: colour = log range (1-80 m)", fill=(90, 90, 90))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    canvas.quantize(colors=128, method=Image.Quantize.MEDIANCUT).save(args.out, optimize=True)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
