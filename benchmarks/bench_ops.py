"""Benchmark of the lidarreg_ops kernels against their plain-PyTorch references.

Times ``window_select_k`` per backend at the two sizes RegFormer++ uses, on a real
KITTI scan, side by side in one run, and prints the median time, the speed-up over
the reference and the peak memory of one call:

* patch embedding: ref 64 x 1792, centres on the 4 x 8 stride grid (16 x 224 = 3584),
  kernel 9 x 15, k = 32, max_dist 0.75 m;
* finest cost volume: ref 16 x 224 (the level-0 points of frame 0), 3584 query points
  (frame 1's level-0 points projected into it), kernel 11 x 41, k = 6, no distance limit.

Also: ``neighbour_mlp_max`` (the patch embedding's MLP and max over those 32 neighbours of
scan 0's stride-grid centres), ``range_scatter`` (the projection's scatter), ``shift_overlap`` (the BEV search's
correlation: scan 0's structure map rotated by 240 yaws against scan 5's, shifts of up to 16
cells), ``rotate_cells`` (scan 0's structure map turned by those 240 yaws), ``slot_max`` (the finest set upconv's pooling, forward and backward, against
``torch.max``), ``cell_height_span`` (a structure map of scans 0 and 5), ``cell_lowest_z`` and
``cell_plane_sums`` (the ground plane's passes over scans 0 and 5), ``scan_rings`` (the lasers of
scan 0 from its point order), ``range_columns`` (the projection's pass over scan 0's points),
``group_median`` (the median elevation of each of scan 0's lasers), ``window_moments`` (the refiner's plane fits of scan 0's level-0 and level-1
points to its dense image) and ``gather_points`` against a plain copy of the same number of bytes (the bound any
gather kernel could reach).

The process lets malloc keep freed memory (:func:`lidarreg.runtime.keep_freed_memory`), as
the ``lidarreg`` commands and the trainer do.

Usage::

    python benchmarks/bench_ops.py [--repeat 9] [--device cpu|cuda] [--threads N] [--json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import lidarreg  # noqa: E402
import lidarreg_ops  # noqa: E402
from lidarreg.layers.surfels import block_windows  # noqa: E402
from lidarreg.runtime import keep_freed_memory  # noqa: E402
from lidarreg_ops import _build  # noqa: E402

from _common import kitti_scan, median_ms, peak_memory_mib, print_table  # noqa: E402


def stride_grid(img: torch.Tensor, sh: int, sw: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Centres (1, H/sh, W/sw, 2) on a stride grid and the xyz there."""
    H, W = img.shape[1:3]
    rows, cols = torch.meshgrid(torch.arange(0, H, sh), torch.arange(0, W, sw), indexing="ij")
    return torch.stack([rows, cols], -1)[None], img[0, rows, cols][None]


def cases(device: torch.device):
    hdl64 = lidarreg.get_sensor("hdl64")
    proj = lidarreg.RangeProjection(hdl64)
    img0 = proj(kitti_scan(0)).xyz
    img1 = proj(kitti_scan(1)).xyz
    cen, q = stride_grid(img0, 4, 8)
    yield "patch embedding 64x1792, 9x15, k=32", dict(ref=img0, centers=cen, query=q, kernel=(9, 15), k=32, max_dist=0.75)
    # level 0 of the network: 16 x 224 images of the stride-grid points
    lvl0 = img0[:, ::4, ::8].contiguous()
    pts1 = img1[:, ::4, ::8].reshape(-1, 3)
    small = dataclasses.replace(hdl64, height=16, width=224)
    pix = lidarreg.RangeProjection(small, rows="elevation").pixel_coords(pts1)
    # points without a pixel (empty or outside the view) still query their clamped pixel
    pix = torch.where(pix >= 0, pix, 0)
    yield "cost volume 16x224, 3584 queries, 11x41, k=6", dict(
        ref=lvl0, centers=pix[None], query=pts1[None], kernel=(11, 41), k=6, max_dist=None)


def structure_maps() -> tuple[torch.Tensor, torch.Tensor]:
    """The (1, 80, 80) bool BEV structure maps of scans 0 and 5."""
    maps = []
    for frame in (0, 5):
        xyz = torch.from_numpy(kitti_scan(frame)[:, :3].copy())[None]
        maps.append(lidarreg.layers.bev_search.bev_structure_map(xyz, torch.ones(xyz.shape[:2], dtype=torch.bool)) > 0)
    return maps[0], maps[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=9)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    keep_freed_memory()  # as the lidarreg commands and the trainer: no fresh pages for every large tensor
    device = torch.device(args.device)
    backends = ["reference"]
    if device.type == "cpu":
        if _build.ensure_loaded("cpu") is None:
            backends.append("cpu")
    elif _build.ensure_loaded("cuda") is None:
        backends.append("cuda")

    results = []

    def by_backend(op: str, case: str, call, kernels=("reference", "cpu")) -> dict:
        """``call(backend)`` timed for each backend (``kernels``; None: all), its rows added to
        ``results``; the outputs by backend."""
        base, outs = None, {}
        for be in [b for b in backends if kernels is None or b in kernels]:
            fn = lambda be=be: call(be)  # noqa: E731
            ms = median_ms(fn, device, repeat=args.repeat)
            base = ms if be == "reference" else base
            outs[be] = fn()
            results.append(dict(op=op, case=case, backend=be, ms=ms, speedup=base / ms,
                                peak_mib=peak_memory_mib(fn, device)))
        return outs

    def identical(outs: dict, same=None) -> None:
        """Marks the last row: every backend's output equals the reference's (all tensors of a tuple)."""
        same = same or (lambda a, b: all(torch.equal(x, y) for x, y in zip(a, b)) if isinstance(a, tuple)
                        else torch.equal(a, b))
        results[-1]["identical"] = all(same(o, outs["reference"]) for o in outs.values())

    for name, kw in cases(torch.device("cpu")):
        kw = {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in kw.items()}
        outs = by_backend("window_select_k", name, lambda be, kw=kw: lidarreg_ops.window_select_k(backend=be, **kw),
                          kernels=None)
        identical(outs)

    # neighbour_mlp_max: the patch embedding's MLP (3 -> 8 -> 8 -> 16) and max over the 32 neighbours
    # window_select_k picks for the 16 x 224 centres of scan 0 (the first case above)
    emb = next(cases(torch.device("cpu")))[1]
    nidx = lidarreg_ops.window_select_k(**emb)[0]
    npts = emb["ref"].reshape(1, -1, 3).to(device)
    ncen = emb["query"].reshape(1, -1, 3).to(device)
    nidx = nidx.reshape(1, ncen.shape[1], -1).to(device)
    gen = torch.Generator().manual_seed(0)
    widths = (3, 8, 8, 16)
    nw = [(torch.randn(o, i, generator=gen) / i ** 0.5).to(device) for i, o in zip(widths[:-1], widths[1:])]
    nb = [(0.1 * torch.randn(o, generator=gen)).to(device) for o in widths[1:]]
    outs = by_backend("neighbour_mlp_max", f"{ncen.shape[1]} centres x {nidx.shape[2]} neighbours, MLP 3-8-8-16",
                      lambda be: lidarreg_ops.neighbour_mlp_max(npts, ncen, nidx, nw, nb, backend=be))
    # (the reference's products run in MKL's summation order, the kernel's in the inputs' order)
    results[-1]["max_abs_diff"] = max(float((o - outs["reference"]).abs().max()) for o in outs.values())

    # range_scatter on the real scan (what RangeProjection runs)
    pts = torch.from_numpy(kitti_scan(0))
    pix = lidarreg.RangeProjection("hdl64", rows="elevation").pixel_coords(pts)
    cell = torch.where(pix[:, 0] >= 0, pix[:, 0] * 1792 + pix[:, 1], -1).to(device)
    key = (pts[:, :3].double() ** 2).sum(1).float().to(device)
    by_backend("range_scatter", f"{pts.shape[0]} points -> 64x1792",
               lambda be: lidarreg_ops.range_scatter(cell, key, 64 * 1792, backend=be), kernels=None)

    # rotate_cells: scan 0's structure map turned by 240 yaws, as the BEV search turns it
    cells, image = (m.to(device) for m in structure_maps())
    psi = torch.arange(240)[None] * (2 * torch.pi / 240)
    cos, sin = psi.cos().to(device), psi.sin().to(device)
    outs = by_backend("rotate_cells", f"80x80 map, {int(cells.sum())} cells, 240 yaws",
                      lambda be: lidarreg_ops.rotate_cells(cells, cos, sin, backend=be))
    identical(outs)

    # shift_overlap: those 240 turned maps against scan 5's
    kernels = outs["reference"]
    outs = by_backend("shift_overlap", f"80x80 maps, 240 yaws, {int(kernels.sum()) // 240} cells, S=16",
                      lambda be: lidarreg_ops.shift_overlap(image, kernels, 16, backend=be))
    identical(outs)

    # slot_max: the finest set upconv's (13019, 8, 64) neighbourhoods (three slots repeat the
    # first, as the upconv pads), forward and backward, against torch.max
    g = torch.Generator().manual_seed(0)
    x = torch.randn(13019, 8, 64, generator=g)
    x[:, 5:] = x[:, :1]
    x, w = x.to(device), torch.randn(13019, 64, generator=g).to(device)

    def slot_max_step(be):
        xx = x.clone().requires_grad_()
        (lidarreg_ops.slot_max(xx, backend=be)[0] * w).sum().backward()
        return xx.grad

    identical(by_backend("slot_max", "(13019, 8, 64), forward + backward", slot_max_step))

    # cell_height_span: the structure maps of a pair (the search's and the confidence's)
    scans = [torch.from_numpy(kitti_scan(f)[:, :3]) for f in (0, 5)]
    n = min(s.shape[0] for s in scans)
    pair = torch.stack([s[:n] for s in scans]).to(device)
    pmask = torch.ones(pair.shape[:2], dtype=torch.bool, device=device)
    identical(by_backend("cell_height_span", f"2 x {n} points -> 80x80 cells",
                         lambda be: lidarreg_ops.cell_height_span(pair, pmask, 1.0, 40.0, backend=be)))

    # cell_lowest_z, cell_plane_sums: the passes of the ground plane over a pair
    coef = torch.tensor([[0.0, 0.0, -1.73]] * 2, device=device)
    ring = dict(cell=1.0, r_min=2.0, r_max=20.0)
    for op, call in (("cell_lowest_z", lambda be: lidarreg_ops.cell_lowest_z(pair, pmask, **ring, backend=be)),
                     ("cell_plane_sums", lambda be: lidarreg_ops.cell_plane_sums(pair, pmask, coef, **ring, band=0.1,
                                                                                 backend=be))):
        identical(by_backend(op, f"2 x {n} points -> 40x40 cells of the 2-20 m ring", call))

    # scan_rings: the lasers of scan 0 from the order of its points
    from lidarreg.layers.projection import _MAX_JUMP, _scan_angles

    x, finite, az, elev = _scan_angles(torch.from_numpy(kitti_scan(0)[:, :3]))
    sel = (finite & ((x[0] != 0) | (x[1] != 0))).nonzero().squeeze(1)
    az, elev = az[sel].to(device), elev[sel].to(device)
    identical(by_backend("scan_rings", f"{az.numel()} points of a KITTI scan -> 64 lasers",
                         lambda be: lidarreg_ops.scan_rings(az, elev, max_jump=_MAX_JUMP, backend=be)))

    # range_columns and group_median: the per-point pass of RangeProjection and its row order
    # (the median elevation of each laser) on scan 0
    from lidarreg.layers.projection import _rings_from_order

    geometry = _scan_angles(torch.from_numpy(kitti_scan(0)[:, :3]))
    ring = _rings_from_order(geometry, 64)
    x, finite, az, elev = (g.to(device) for g in geometry)
    sensor = lidarreg.get_sensor("hdl64")
    kw = dict(width=sensor.width, min_range=float(sensor.min_range), max_range=float(sensor.max_range))
    ok = ring >= 0
    elev_deg, ring = torch.rad2deg(geometry[3][ok]).to(device), ring[ok].to(device)
    point_cases = (("range_columns", f"{x.shape[1]} points of a KITTI scan, 1792 columns",
                    lambda be: lidarreg_ops.range_columns(x, finite, az, elev, backend=be, **kw)),
                   ("group_median", f"{ring.numel()} elevations of a KITTI scan, 64 lasers",
                    lambda be: lidarreg_ops.group_median(elev_deg, ring, backend=be)))
    for op, case, call in point_cases:
        identical(by_backend(op, case, call))

    # window_moments: the plane fits of block_planes at levels 0 and 1 of a 64 x 1792 scan
    img = lidarreg.RangeProjection("hdl64")([torch.from_numpy(kitti_scan(0)[:, :3])])
    for sh, sw, radius in ((4, 8, 0.5), (8, 16, 1.0)):
        centres = img.xyz[:, ::sh, ::sw].contiguous().to(device)
        wargs = block_windows(tuple(img.mask.shape[1:]), tuple(centres.shape[1:3]))
        xyz, msk = img.xyz.to(device), img.mask.to(device)
        outs = by_backend("window_moments", f"{centres.shape[1]}x{centres.shape[2]} centres, "
                          f"{wargs['window'][0]}x{wargs['window'][1]} windows",
                          lambda be, centres=centres, wargs=wargs, radius=radius: lidarreg_ops.window_moments(
                              xyz, msk, centres, radius, backend=be, **wargs))
        identical(outs, lambda a, b: torch.equal(a[0], b[0]) and torch.equal(a[3], b[3])
                  and torch.allclose(a[2], b[2], rtol=0, atol=1e-9))

    # gather_points vs a copy of the same bytes: the bound for any gather kernel
    feats = torch.randn(1, 3584, 64, device=device)
    idx = torch.randint(-1, 3584, (1, 3584, 32), device=device)
    out_like = torch.empty(1, 3584 * 32, 64, device=device)
    g_ms = median_ms(lambda: lidarreg_ops.gather_points(feats, idx), device, repeat=args.repeat)
    c_ms = median_ms(lambda: out_like.clone(), device, repeat=args.repeat)
    results.append(dict(op="gather_points", case="(1,3584,64) by (1,3584,32)", backend="torch", ms=g_ms,
                        speedup=c_ms / g_ms, peak_mib=None, note="speedup column = copy time / gather time"))

    info = dict(device=str(device), cpu=platform.processor() or platform.machine(), threads=torch.get_num_threads(),
                torch=torch.__version__, gpu=torch.cuda.get_device_name(device) if device.type == "cuda" else None)
    if args.json:
        print(json.dumps(dict(info=info, results=results), indent=2))
        return 0
    print(f"device {device} ({info['gpu'] or info['cpu']}), torch {torch.__version__}, {info['threads']} threads")
    print_table(results, [("op", "op", "s"), ("case", "case", "s"), ("backend", "backend", "s"), ("ms", "median ms", ".2f"),
                          ("speedup", "x reference", ".1f"), ("peak_mib", "peak MiB", ".1f")])
    for r in results:
        if "identical" in r:
            print(f"{r['case']}: kernels identical to the reference: {r['identical']}"
                  + (" (counts and rows; the moments to 1e-9)" if r["op"] == "window_moments" else ""))
        if "max_abs_diff" in r:
            print(f"{r['case']}: largest difference from the reference: {r['max_abs_diff']:.1e}")
    print("gather_points 'x reference' = time of a plain copy of the output / gather time (1.0 = copy speed)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
