"""Figures of the evaluation (matplotlib, imported lazily, the non-interactive Agg backend).

* :func:`plot_recall_curves`: registration recall against the RTE and the RRE threshold
  (the paper's Fig. 6), one curve per method;
* :func:`plot_trajectory`: the top view of a ground-truth and an estimated trajectory;
* :func:`plot_learning_curves`: held-out validation results against training steps, one
  line per run (RR in both directions, mean RTE, mean RRE).

Both write a PNG (or any format matplotlib knows from the extension) and return its path.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["plot_learning_curves", "plot_recall_curves", "plot_trajectory", "pyplot", "save_figure", "top_view_axes"]


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the non-interactive Agg backend (figures written to files)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | os.PathLike[str]) -> Path:
    """Write ``fig`` to ``path`` (PNG at 120 dpi, folders created) and close it; returns the path."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120, bbox_inches="tight")
    pyplot().close(fig)
    return out


def plot_recall_curves(
    errors: Mapping[str, tuple[Any, Any]],
    path: str | os.PathLike[str],
    *,
    rte_thresholds: Sequence[float] | None = None,
    rre_thresholds: Sequence[float] | None = None,
    rte_threshold: float = 2.0,
    rre_threshold: float = 5.0,
    title: str | None = None,
) -> Path:
    """Recall-vs-threshold curves (RegFormer++ Fig. 6): left RTE, right RRE.

    Args:
        errors: ``{method label: (rte (N,) m, rre (N,) degrees)}``.
        path: the image file to write.
        rte_thresholds: x values of the left panel (m); default 0 .. ``rte_threshold``.
        rre_thresholds: x values of the right panel (degrees); default 0 .. ``rre_threshold``.
        rte_threshold, rre_threshold: the fixed threshold of the other criterion
            (:func:`lidarreg.evaluation.metrics.recall_curve`); the curves end at the method's RR.
        title: figure title.

    Returns:
        The path written.
    """
    from .metrics import recall_curve

    xt = np.linspace(0.0, rte_threshold, 41) if rte_thresholds is None else np.asarray(rte_thresholds, float)
    xr = np.linspace(0.0, rre_threshold, 51) if rre_thresholds is None else np.asarray(rre_thresholds, float)
    plt = pyplot()
    fig, (ax_t, ax_r) = plt.subplots(1, 2, figsize=(10, 4))
    for label, (e_t, e_r) in errors.items():
        yt = recall_curve(e_t, e_r, xt, vary="rte", rre_threshold=rre_threshold)
        yr = recall_curve(e_t, e_r, xr, vary="rre", rte_threshold=rte_threshold)
        ax_t.plot(xt, 100 * yt, label=label)
        ax_r.plot(xr, 100 * yr, label=label)
    ax_t.set_xlabel("RTE threshold (m)")
    ax_t.set_ylabel(f"registration recall (%), RRE < {rre_threshold:g} deg")
    ax_r.set_xlabel("RRE threshold (deg)")
    ax_r.set_ylabel(f"registration recall (%), RTE < {rte_threshold:g} m")
    for ax in (ax_t, ax_r):
        ax.set_ylim(0, 100)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right")
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


def top_view_axes(positions: np.ndarray) -> tuple[int, int]:
    """The two axes of a top view: the coordinate with the least extent is taken as "up" and dropped.

    (KITTI camera poses: y points down, so the view is x-z; LiDAR poses: x-y.)
    """
    P = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    extent = P.max(0) - P.min(0) if len(P) else np.zeros(3)
    up = int(np.argmin(extent))
    a, b = [i for i in range(3) if i != up]
    return a, b


def plot_trajectory(
    gt: Any,
    est: Any,
    path: str | os.PathLike[str],
    *,
    align_first: bool = True,
    axes: tuple[int, int] | None = None,
    title: str | None = None,
    labels: tuple[str, str] = ("ground truth", "estimate"),
) -> Path:
    """Top view of a ground-truth and an estimated trajectory.

    Args:
        gt: (N, 4, 4) poses; est: (N, 4, 4) poses of the same frames.
        path: the image file to write.
        align_first: express the estimate in the ground truth's world by matching the
            first poses (``gt[0] inv(est[0]) est``), so that both start together.
        axes: the two coordinates to draw (default: :func:`top_view_axes` of the ground truth).
        title: figure title.
        labels: legend labels.

    Returns:
        The path written.
    """
    G = np.asarray(gt, dtype=np.float64)
    E = np.asarray(est, dtype=np.float64)
    if G.ndim != 3 or G.shape[1:] != (4, 4) or E.ndim != 3 or E.shape[1:] != (4, 4):
        raise ValueError(f"gt and est: expected (N, 4, 4) poses, got {G.shape} and {E.shape}")
    if align_first and len(G) and len(E):
        E = G[0] @ np.linalg.inv(E[0]) @ E
    a, b = top_view_axes(G[:, :3, 3]) if axes is None else axes
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(G[:, a, 3], G[:, b, 3], "k-", lw=1.5, label=labels[0])
    ax.plot(E[:, a, 3], E[:, b, 3], "r-", lw=1.0, label=labels[1])
    if len(G):
        ax.plot(G[0, a, 3], G[0, b, 3], "ko", ms=5, label="start")
    names = "xyz"
    ax.set_xlabel(f"{names[a]} (m)")
    ax.set_ylabel(f"{names[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    if title:
        ax.set_title(title)
    return save_figure(fig, path)


def plot_learning_curves(
    runs: Mapping[str, Sequence[Mapping[str, Any]]],
    path: str | os.PathLike[str],
    *,
    title: str | None = None,
) -> Path:
    """Validation results against training steps: RR, mean RTE and mean RRE, per direction
    (forward solid, reverse dashed) where the records have them; the RTE panel also shows
    the RTE of the best constant translation (``constant_rte``), the level of a network that
    has not learned translation.

    Args:
        runs: ``{run label: records}``, each record a mapping with ``step`` and the keys of
            :class:`lidarreg.train.validation.Validator` (``rr_forward``, ``rr_reverse``,
            ``rr``, ``rte_mean_all``, ``rre_mean_all``); the ``val`` records of a run's
            ``metrics.jsonl`` (:func:`lidarreg.train.validation.read_validation`).
        path: the image file to write.
        title: figure title.

    Returns:
        The path written. Raises ``ValueError`` when no run has a record.
    """
    if not runs or not any(len(r) for r in runs.values()):
        raise ValueError("plot_learning_curves needs at least one run with validation records")
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), constrained_layout=True)
    for k, (label, recs) in enumerate(runs.items()):
        color = f"C{k}"
        steps = [r["step"] for r in recs]
        if any("rr_forward" in r for r in recs):
            axes[0].plot(steps, [100 * (r.get("rr_forward") or 0) for r in recs], "-", color=color,
                         label=f"{label}, forward")
            axes[0].plot(steps, [100 * (r.get("rr_reverse") or 0) for r in recs], "--", color=color,
                         label=f"{label}, reverse")
        else:
            axes[0].plot(steps, [100 * (r.get("rr") or 0) for r in recs], "-", color=color, label=label)
        for ax, key in ((axes[1], "rte_mean_all"), (axes[2], "rre_mean_all")):
            if any(f"{key}_forward" in r for r in recs):  # per direction, like the recall
                for d, style in (("forward", "-"), ("reverse", "--")):
                    ax.plot(steps, [r.get(f"{key}_{d}", r.get(key)) for r in recs], style, color=color,
                            label=f"{label}, {d}")
            else:
                ax.plot(steps, [r.get(key) for r in recs], "-", color=color, label=label)
        if k == 0 and any(r.get("constant_rte") is not None for r in recs):
            axes[1].plot(steps, [r.get("constant_rte") for r in recs], ":", color="0.4",
                         label="best constant translation")
    axes[0].set_ylabel("registration recall (%)")
    axes[0].set_ylim(-2, 102)
    axes[1].set_ylabel("mean RTE, all pairs (m)")
    axes[2].set_ylabel("mean RRE, all pairs (deg)")
    for ax in axes:
        ax.set_xlabel("training step")
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[1].legend(fontsize=7)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)
