"""``lidarreg demo``: the main job on the embedded defaults.

Simulates a short seeded drive and registers its 10-frame-apart pairs with the bundled
RegFormer++ alone, with RegFormer++ polished by GICP (what ``--refine gicp`` does), with the
network's BEV structure search alone (no learned weight) and polished by GICP, and with the
classical pipelines: coarse-to-fine GICP, KISS-ICP (pairwise) and GICP from the identity.
Prints a side-by-side table (with the share of pairs each method's confidence accepts), says
so when the network loses to a classical pipeline or to its own search, and writes the recall
curves and an attention-weight image (the paper's Fig. 10) as PNG.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional

import typer

from ._app import UserError, app, echo_json, user_errors

if TYPE_CHECKING:
    import numpy as np

#: the row of the network alone, and of its estimate polished by GICP
NETWORK = "RegFormer++ (bundled)"
POLISHED = f"{NETWORK} + GICP"
#: the rows of the network's BEV search alone (no learned weight), and polished by GICP: what
#: the network's learned layers add is the difference to its rows
SEARCH = "BEV search (no network)"
SEARCH_POLISHED = "BEV search + GICP"
#: the classical rows: (label, name of :func:`lidarreg.evaluation.baselines.make_baseline`), strongest first
CLASSICAL = (
    ("GICP multi-scale (small_gicp)", "gicp-multiscale"),
    ("KISS-ICP (pairwise)", "kiss-icp"),
    ("GICP (small_gicp)", "gicp"),
)


def free_cores() -> int:
    """The CPU cores the 1-minute load average leaves free, at least 1.

    Torch threads that wait on cores busy with other work run many times slower than one
    thread alone (their barriers spin), so the network gets only the idle cores."""
    cores = os.cpu_count() or 1
    try:
        busy = os.getloadavg()[0]
    except OSError:  # no load average on this platform
        return cores
    return max(1, min(cores, int(round(cores - busy))))


def classical_methods() -> tuple[dict[str, Any], dict[str, str]]:
    """``({label: method}, {label: reason})``: the classical rows that run here, and those that
    cannot (KISS-ICP without the optional kiss-icp package) with the reason."""
    from ..evaluation.baselines import make_baseline

    methods, skipped = {}, {}
    for label, name in CLASSICAL:
        try:
            methods[label] = make_baseline(name)
        except ImportError as exc:
            skipped[label] = str(exc)
    return methods, skipped


def _score(estimates: Sequence[Any], gts: np.ndarray, seconds: Sequence[float],
           kind: str) -> tuple[dict[str, Any], tuple[np.ndarray, np.ndarray]]:
    """``(row, (rte (P,), rre (P,)))`` of P :class:`~lidarreg.evaluation.baselines.Estimate` against
    ``gts`` (P, 4, 4)."""
    import numpy as np

    from ..evaluation.metrics import registration_errors, summarize

    rte, rre = registration_errors(np.stack([e.transform for e in estimates]), gts)
    row = {**summarize(rte, rre).to_dict(), "accepted": float(np.mean([e.accepted for e in estimates])),
           "confidence_mean": float(np.mean([e.confidence for e in estimates])),
           "ms_per_pair": 1e3 * float(np.median(seconds)), "kind": kind}
    return row, (rte, rre)


def _with_polish(scans: Sequence[Any], pairs: Sequence[tuple[int, int]], method: Any, label: str,
                 polished_label: str, progress: bool) -> tuple[dict[str, list], dict[str, list]]:
    """Estimates and times of ``method`` and of its estimate polished by GICP (timed as method
    plus polish), ``({label: [Estimate]}, {label: [s]})``."""
    import numpy as np

    from tqdm import tqdm

    from ..evaluation.baselines import Refined, estimate, make_refiner, score_pose

    polished = Refined(method, make_refiner("gicp"), name=polished_label)
    polished(scans[0].points, scans[1].points)  # warm-up of both
    est = {label: [], polished_label: []}
    secs = {label: [], polished_label: []}
    for i, j in tqdm(pairs, unit="pair", desc=polished_label, disable=not progress):
        src, tgt = scans[i].points, scans[j].points
        t0 = time.perf_counter()
        e = estimate(method, src, tgt)
        t1 = time.perf_counter()
        T_polished = polished.refine(src, tgt, np.asarray(e.transform, dtype=np.float64))  # as Refined.__call__
        t2 = time.perf_counter()
        est[label].append(e)
        est[polished_label].append(score_pose(src, tgt, T_polished))
        secs[label].append(t1 - t0)
        secs[polished_label].append(t2 - t0)
    return est, secs


def compare(scans: Sequence[Any], pairs: Sequence[tuple[int, int]], network: Any, classical: Mapping[str, Any],
            *, search: Any = None,
            progress: bool = False) -> tuple[dict[str, dict], dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Register every pair ``(i, j)`` (source ``scans[i]``, target ``scans[j]``) with every method.

    Rows: :data:`NETWORK` (``network`` from the identity), :data:`POLISHED` (its estimate
    polished by :func:`lidarreg.evaluation.baselines.make_refiner` ``("gicp")``, timed as network plus
    polish), :data:`SEARCH` and :data:`SEARCH_POLISHED` (``search``, the network's BEV search
    alone, and polished; left out when ``search`` is None), then ``classical`` in order (each
    from the identity). Each method is called once untimed on the first two scans first
    (kernels, caches).

    Args:
        scans: simulated scans with ``points`` (N, 4) and world ``pose`` (4, 4).
        pairs: P (source, target) indices.
        network: a harness method (:class:`lidarreg.evaluation.harness.LearnedMethod`).
        classical: ``{label: method}``.
        search: the search alone (:class:`lidarreg.evaluation.baselines.BEVSearchRegistration`), or None.

    Returns:
        ``({label: row}, {label: (rte (P,) m, rre (P,) degrees)})``; a row is the summary's
        fields (``rr``, ``rte_mean_success``, ...), ``accepted`` (the share of pairs whose
        confidence accepts the pose), ``confidence_mean``, ``ms_per_pair`` (median) and
        ``kind`` (``"learned"`` or ``"classical"``: the search has no learned weight).
    """
    import numpy as np

    from tqdm import tqdm

    from ..evaluation.baselines import estimate

    gts = np.stack([np.linalg.inv(scans[j].pose) @ scans[i].pose for i, j in pairs])
    rows, errors = {}, {}
    runs = [(network, NETWORK, POLISHED, "learned")]
    if search is not None:
        runs.append((search, SEARCH, SEARCH_POLISHED, "classical"))
    for method, label, polished_label, kind in runs:
        est, secs = _with_polish(scans, pairs, method, label, polished_label, progress)
        for name in (label, polished_label):
            rows[name], errors[name] = _score(est[name], gts, secs[name], kind)
    first = (scans[0].points, scans[1].points)
    for label, method in classical.items():
        method(*first)
        estimates, times = [], []
        for i, j in tqdm(pairs, unit="pair", desc=label, disable=not progress):
            t0 = time.perf_counter()
            e = estimate(method, scans[i].points, scans[j].points)
            times.append(time.perf_counter() - t0)  # (the confidence of a classical pose is timed with it)
            estimates.append(e)
        rows[label], errors[label] = _score(estimates, gts, times, "classical")
    return rows, errors


def losses(rows: Mapping[str, Mapping[str, Any]]) -> list[dict[str, Any]]:
    """For each learned row that a classical row beats on RR (strictly): ``{"method", "rr",
    "loses_to": [{"method", "rr"}, ...]}``, the winners by RR, highest first."""
    classical = [(k, r["rr"]) for k, r in rows.items() if r.get("kind") == "classical"]
    out = []
    for name, r in rows.items():
        if r.get("kind") != "learned":
            continue
        beaten = sorted(((k, rr) for k, rr in classical if rr > r["rr"]), key=lambda x: -x[1])
        if beaten:
            out.append({"method": name, "rr": r["rr"], "loses_to": [{"method": k, "rr": rr} for k, rr in beaten]})
    return out


def loss_lines(found: Sequence[Mapping[str, Any]]) -> list[str]:
    """One line per entry of :func:`losses`, naming the classical method(s) that win."""
    lines = []
    for e in found:
        best, *others = e["loses_to"]
        line = (f"{e['method']} loses to {best['method']} on RR "
                f"({100 * e['rr']:.1f} % against {100 * best['rr']:.1f} %)")
        if others:
            line += "; also to " + ", ".join(f"{o['method']} ({100 * o['rr']:.1f} %)" for o in others)
        lines.append(line)
    return lines


def format_table(rows: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The comparison: a header, a rule, one line per row; columns separated by two or more
    spaces (method, RR %, RTE / RRE over successful pairs, over all pairs, the share of pairs
    the confidence accepts, ms per pair)."""
    w = max([24, *(len(k) + 1 for k in rows)])
    header = (f"{'method':{w}s} {'RR %':>7s} {'RTE m (succ)':>13s} {'RRE deg (succ)':>15s} {'RTE m (all)':>12s} "
              f"{'RRE deg (all)':>14s} {'accepted %':>11s} {'ms/pair':>8s}")

    def f(v, d=3):
        return "n/a" if v is None else f"{v:.{d}f}"

    lines = [header, "-" * len(header)]
    for name, r in rows.items():
        acc = r.get("accepted")
        lines.append(f"{name:{w}s} {100 * r['rr']:7.1f} {f(r['rte_mean_success']):>13s} {f(r['rre_mean_success']):>15s} "
                     f"{f(r['rte_mean_all']):>12s} {f(r['rre_mean_all']):>14s} "
                     f"{'n/a' if acc is None else f'{100 * acc:.1f}':>11s} {r['ms_per_pair']:8.0f}")
    return lines


def _attention_figure(model, source: np.ndarray, target: np.ndarray, path: Path) -> Path:
    """Range image of the source (depth) and the initial pose head's weight per pixel."""
    import numpy as np
    import torch

    from ..evaluation.plots import pyplot, save_figure

    img = model.project([source])
    with torch.no_grad():
        out = model([source], [target], return_attention=True)
    att = out.attention[0].cpu().numpy()  # (h3, w3)
    H, W = img.mask.shape[1:]
    up = np.kron(att, np.ones((int(np.ceil(H / att.shape[0])), int(np.ceil(W / att.shape[1])))))[:H, :W]
    depth = np.linalg.norm(img.xyz[0].cpu().numpy(), axis=-1)
    valid = img.mask[0].cpu().numpy()
    plt = pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(12, 3.2), constrained_layout=True)
    axes[0].imshow(np.where(valid, depth, np.nan), aspect="auto", cmap="viridis", interpolation="nearest")
    axes[0].set_title("source range image (depth, m)")
    shown = axes[1].imshow(np.where(valid, up, np.nan), aspect="auto", cmap="inferno", interpolation="nearest")
    axes[1].set_title("attention weight of the initial pose head per pixel (Fig. 10)")
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(shown, ax=axes[1], fraction=0.02)
    return save_figure(fig, path)


@app.command()
def demo(
    frames: int = typer.Option(40, "--frames", min=12, help="frames of the simulated drive (10 Hz)"),
    seed: int = typer.Option(1000, "--seed", help="seed of the drive (the bundled model never saw seeds >= 1000)"),
    gap: int = typer.Option(10, "--gap", min=1, help="frame gap of the pairs"),
    out: Path = typer.Option(Path("lidarreg_demo"), "--out", help="folder for the PNG figures"),
    as_json: bool = typer.Option(False, "--json", help="print machine-readable JSON"),
    threads: Optional[int] = typer.Option(None, "--threads", min=1,
                                          help="torch threads of the network (default: the cores the load average "
                                               "leaves free, at least 1)"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show progress bars"),
) -> None:
    """Simulate a drive, register its pairs with the bundled RegFormer++ (alone and polished by
    GICP), with its BEV search alone (no network; alone and polished) and with classical
    pipelines (multi-scale GICP, KISS-ICP, GICP), compare.

    Every method starts from the identity (the polish from the method's estimate). The column
    'accepted %' is the share of pairs whose pose the method's confidence accepts. When a
    learned row (the network alone, or polished) loses on RR to a classical pipeline or to the
    search alone, a line after the table says so, naming it. Writes OUT/recall.png (recall vs threshold,
    the paper's Fig. 6) and OUT/attention.png (the pose head's attention per pixel over the
    range image, Fig. 10). KISS-ICP's row needs the optional kiss-icp package; without it the
    row is left out with the reason.

    Example: lidarreg demo --frames 40 --seed 1000 --out lidarreg_demo
    """
    import torch
    from tqdm import tqdm

    from ..data.sim import Simulator
    from ..evaluation.baselines import BEVSearchRegistration
    from ..evaluation.harness import LearnedMethod
    from ..evaluation.plots import plot_recall_curves
    from ..models import registry

    if gap >= frames:
        raise UserError(f"--gap {gap} leaves no pair in a drive of {frames} frames: use a gap below --frames")
    threads = threads or free_cores()
    torch.set_num_threads(threads)
    with user_errors("bundled weights"):
        model = registry.load_pretrained()
    card = registry.pretrained_card()
    sim = Simulator("hdl64", seed=seed)
    scans = list(tqdm(sim.scans(frames), total=frames, unit="scan", desc="simulate hdl64", disable=not progress))
    pairs = [(i, i + gap) for i in range(frames - gap)]
    classical, skipped = classical_methods()
    search = BEVSearchRegistration(model=model)
    rows, errors = compare(scans, pairs, LearnedMethod(model, NETWORK), classical, search=search, progress=progress)
    lost = losses(rows)
    out.mkdir(parents=True, exist_ok=True)
    curve = plot_recall_curves(errors, out / "recall.png", title=f"simulated HDL-64 drive, seed {seed}, {gap}-frame pairs")
    attention = _attention_figure(model, scans[0].points, scans[gap].points, out / "attention.png")
    if as_json:
        echo_json({"pairs": len(pairs), "methods": rows, "losses": lost, "skipped": skipped, "threads": threads,
                   "figures": [str(curve), str(attention)], "weights": card.get("training", {})})
        return
    typer.echo(f"\n{len(pairs)} pairs {gap} frames apart, simulated HDL-64 drive (seed {seed}), "
               f"success = RTE < 2 m and RRE < 5 deg\n")
    for line in format_table(rows):
        typer.echo(line)
    notes = loss_lines(lost) + [f"{label}: not run: {reason}" for label, reason in skipped.items()]
    if notes:
        typer.echo("\n" + "\n".join(notes))
    typer.echo(f"\nthe network ran on {threads} torch thread(s), the classical methods on 1")
    typer.echo(f"wrote {curve} and {attention}")
