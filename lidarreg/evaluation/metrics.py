"""Registration metrics: RTE, RRE, registration recall (RegFormer++ Sec. 4.1, Eq. 21-22).

Per pair, with ``T = [[R, t], [0, 1]]`` the estimated and ``T* = [[R*, t*], [0, 1]]``
the ground-truth source -> target transform (``docs/conventions.md``):

* **RTE** (Eq. 22): ``|t - t*|_2`` in metres;
* **RRE** (Eq. 21): the geodesic angle ``arccos((tr(R^T R*) - 1) / 2)`` in degrees
  (:func:`lidarreg.geometry.rre_deg`, computed stably with ``atan2``).

A pair is **successful** when ``RRE < rre_threshold`` (5 degrees) **and**
``RTE < rte_threshold`` (2 m); both inequalities are strict and both thresholds are
parameters. The summary (:class:`RegistrationSummary`) fixes the evaluation defects of
the public reference code (IRMVLab/RegFormer):

* the registration recall ``RR`` is ``successes / N`` over **all** N pairs (not N - 1);
* means and standard deviations of RTE and RRE are given twice, labelled: over the
  successful pairs (``*_success``, what GeoTransformer's ``eval.py`` and the RegFormer code
  report) and over all pairs (``*_all``, what GeoTransformer's ``test.py`` reports).

Standard deviations are population ones (``np.std``, ``ddof=0``). A statistic over an
empty set (no successful pair) is NaN (``None`` in :meth:`RegistrationSummary.to_dict`).

A pair whose estimate is not a finite transform (a method that diverged) is never
successful; its RTE and RRE are NaN, it counts in ``N`` (so it lowers RR), it is counted
in ``invalid``, and it cannot enter a mean: ``*_all`` statistics are over the pairs with
finite errors (``pairs - invalid`` of them).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch

from ..geometry import as_transforms, rre_deg, rte

__all__ = [
    "DEFAULT_RRE_THRESHOLDS",
    "DEFAULT_RTE_THRESHOLDS",
    "ConfidenceSummary",
    "RegistrationSummary",
    "auroc",
    "summarize_confidence",
    "per_sequence_summaries",
    "recall_curve",
    "registration_errors",
    "success_mask",
    "summarize",
]

#: RTE thresholds (m) of the recall-vs-threshold curve (the paper's Fig. 6): 0 .. 2 m
DEFAULT_RTE_THRESHOLDS = np.linspace(0.0, 2.0, 41)
#: RRE thresholds (degrees) of the recall-vs-threshold curve (the paper's Fig. 6): 0 .. 5 degrees
DEFAULT_RRE_THRESHOLDS = np.linspace(0.0, 5.0, 51)


def registration_errors(T_pred: object, T_gt: object) -> tuple[np.ndarray, np.ndarray]:
    """RTE (m) and RRE (degrees) of estimated vs ground-truth source -> target transforms.

    Args:
        T_pred: (N, 4, 4) or (4, 4) estimates.
        T_gt: (N, 4, 4) or (4, 4) ground truth (broadcast against ``T_pred``).

    Returns:
        ``(rte (N,), rre (N,))`` float64; NaN for a pair whose estimate is not finite.
    """
    P = as_transforms(T_pred, "T_pred")
    G = as_transforms(T_gt, "T_gt")
    P, G = np.broadcast_arrays(P, G)
    finite = np.all(np.isfinite(P.reshape(len(P), -1)), axis=1)
    Pc = np.where(finite[:, None, None], P, np.eye(4))
    Pt, Gt = torch.from_numpy(np.ascontiguousarray(Pc)), torch.from_numpy(np.ascontiguousarray(G))
    e_t = rte(Pt[:, :3, 3], Gt[:, :3, 3]).numpy()
    e_r = rre_deg(Pt[:, :3, :3], Gt[:, :3, :3]).numpy()
    e_t = np.where(finite, e_t, np.nan)
    e_r = np.where(finite, e_r, np.nan)
    return e_t, e_r


def _errors(rte_m: object, rre_deg_: object) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(rte_m, dtype=np.float64).reshape(-1)
    r = np.asarray(rre_deg_, dtype=np.float64).reshape(-1)
    if t.shape != r.shape:
        raise ValueError(f"rte and rre must have the same length, got {t.size} and {r.size}")
    return t, r


def _check_threshold(name: str, value: float) -> float:
    v = float(value)
    if not v > 0 or not math.isfinite(v):
        raise ValueError(f"{name}: expected a positive finite threshold, got {value!r}")
    return v


def success_mask(rte_m: object, rre_deg_: object, *, rte_threshold: float = 2.0, rre_threshold: float = 5.0) -> np.ndarray:
    """``(N,)`` bool: ``RTE < rte_threshold`` and ``RRE < rre_threshold`` (NaN errors: False)."""
    t, r = _errors(rte_m, rre_deg_)
    _check_threshold("rte_threshold", rte_threshold)
    _check_threshold("rre_threshold", rre_threshold)
    with np.errstate(invalid="ignore"):
        return (t < rte_threshold) & (r < rre_threshold)


@dataclass(frozen=True)
class RegistrationSummary:
    """Registration statistics of a set of pairs.

    Attributes:
        pairs: N, every pair evaluated.
        successes: pairs with RTE < ``rte_threshold`` and RRE < ``rre_threshold``.
        invalid: pairs whose estimate was not a finite transform (never successful).
        rr: registration recall, ``successes / pairs`` (a fraction in [0, 1]; NaN if N = 0).
        rte_mean_success, rte_std_success: RTE (m) over the successful pairs.
        rre_mean_success, rre_std_success: RRE (degrees) over the successful pairs.
        rte_mean_all, rte_std_all: RTE (m) over all pairs (with finite errors).
        rre_mean_all, rre_std_all: RRE (degrees) over all pairs (with finite errors).
        rte_median_all, rre_median_all: medians over all pairs (with finite errors).
        rte_threshold: m; rre_threshold: degrees.
    """

    pairs: int
    successes: int
    invalid: int
    rr: float
    rte_mean_success: float
    rte_std_success: float
    rre_mean_success: float
    rre_std_success: float
    rte_mean_all: float
    rte_std_all: float
    rre_mean_all: float
    rre_std_all: float
    rte_median_all: float
    rre_median_all: float
    rte_threshold: float
    rre_threshold: float

    def to_dict(self) -> dict[str, float | int | None]:
        """JSON-ready dict; NaN statistics become ``None``."""
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in asdict(self).items()}

    def format(self) -> str:
        """A human-readable block (RR in %, RTE in m, RRE in degrees)."""

        def f(x: float, unit: str, scale: float = 1.0, digits: int = 3) -> str:
            return "n/a" if math.isnan(x) else f"{x * scale:.{digits}f}{unit}"

        lines = [
            f"pairs: {self.pairs}  successes: {self.successes}  invalid: {self.invalid}",
            f"RR (RTE < {self.rte_threshold:g} m and RRE < {self.rre_threshold:g} deg): {f(self.rr, ' %', 100, 2)}",
            f"over successful pairs: RTE {f(self.rte_mean_success, ' m')} +- {f(self.rte_std_success, ' m')}, "
            f"RRE {f(self.rre_mean_success, ' deg')} +- {f(self.rre_std_success, ' deg')}",
            f"over all pairs:        RTE {f(self.rte_mean_all, ' m')} +- {f(self.rte_std_all, ' m')}, "
            f"RRE {f(self.rre_mean_all, ' deg')} +- {f(self.rre_std_all, ' deg')}",
        ]
        return "\n".join(lines)


def _stat(fn, x: np.ndarray) -> float:
    return float(fn(x)) if x.size else float("nan")


def summarize(
    rte_m: object, rre_deg_: object, *, rte_threshold: float = 2.0, rre_threshold: float = 5.0
) -> RegistrationSummary:
    """Summarise per-pair errors (see the module docstring for the definitions).

    Args:
        rte_m: (N,) RTE in metres (NaN: the pair's estimate was invalid).
        rre_deg_: (N,) RRE in degrees.
        rte_threshold: success needs RTE < this (m), 2.0 by default (the paper's).
        rre_threshold: success needs RRE < this (degrees), 5.0 by default (the paper's).

    Returns:
        :class:`RegistrationSummary`; ``rr = successes / N``.
    """
    t, r = _errors(rte_m, rre_deg_)
    ok = success_mask(t, r, rte_threshold=rte_threshold, rre_threshold=rre_threshold)
    finite = np.isfinite(t) & np.isfinite(r)
    n = int(t.size)
    s = int(ok.sum())
    return RegistrationSummary(
        pairs=n,
        successes=s,
        invalid=int(n - finite.sum()),
        rr=s / n if n else float("nan"),
        rte_mean_success=_stat(np.mean, t[ok]),
        rte_std_success=_stat(np.std, t[ok]),
        rre_mean_success=_stat(np.mean, r[ok]),
        rre_std_success=_stat(np.std, r[ok]),
        rte_mean_all=_stat(np.mean, t[finite]),
        rte_std_all=_stat(np.std, t[finite]),
        rre_mean_all=_stat(np.mean, r[finite]),
        rre_std_all=_stat(np.std, r[finite]),
        rte_median_all=_stat(np.median, t[finite]),
        rre_median_all=_stat(np.median, r[finite]),
        rte_threshold=float(rte_threshold),
        rre_threshold=float(rre_threshold),
    )


def per_sequence_summaries(
    sequences: Sequence[object], rte_m: object, rre_deg_: object, *, rte_threshold: float = 2.0, rre_threshold: float = 5.0
) -> dict[str, RegistrationSummary]:
    """One :class:`RegistrationSummary` per sequence label, in order of first appearance.

    Args:
        sequences: (N,) labels (any type; keys are their ``str``).
        rte_m, rre_deg_: (N,) errors.
    """
    t, r = _errors(rte_m, rre_deg_)
    labels = [str(s) for s in sequences]
    if len(labels) != t.size:
        raise ValueError(f"sequences: expected {t.size} labels (one per pair), got {len(labels)}")
    out: dict[str, RegistrationSummary] = {}
    arr = np.array(labels, dtype=object)
    for lab in dict.fromkeys(labels):
        sel = arr == lab
        out[lab] = summarize(t[sel], r[sel], rte_threshold=rte_threshold, rre_threshold=rre_threshold)
    return out


def recall_curve(
    rte_m: object,
    rre_deg_: object,
    thresholds: Iterable[float],
    *,
    vary: str = "rte",
    rte_threshold: float | None = 2.0,
    rre_threshold: float | None = 5.0,
) -> np.ndarray:
    """Registration recall as a function of one threshold (the paper's Fig. 6).

    With ``vary="rte"`` the value at threshold ``x`` is the fraction of all N pairs with
    ``RTE < x`` and ``RRE < rre_threshold``; with ``vary="rre"``, ``RRE < x`` and
    ``RTE < rte_threshold``. The fixed criterion keeps the default success definition, so
    the RTE curve at 2 m (and the RRE curve at 5 degrees) equals ``summarize(...).rr``;
    pass ``None`` as the fixed threshold to vary one criterion alone.

    Args:
        rte_m, rre_deg_: (N,) errors.
        thresholds: the x values (m for ``"rte"``, degrees for ``"rre"``).
        vary: ``"rte"`` or ``"rre"``.
        rte_threshold, rre_threshold: the fixed threshold of the other criterion, or None.

    Returns:
        (len(thresholds),) recall fractions (non-decreasing in the threshold).
    """
    if vary not in ("rte", "rre"):
        raise ValueError(f"vary: expected 'rte' or 'rre', got {vary!r}")
    t, r = _errors(rte_m, rre_deg_)
    x = np.asarray(list(thresholds), dtype=np.float64)
    n = t.size
    if n == 0:
        return np.full(x.shape, np.nan)
    with np.errstate(invalid="ignore"):
        if vary == "rte":
            other = np.ones(n, bool) if rre_threshold is None else r < rre_threshold
            e = np.where(other, t, np.nan)
        else:
            other = np.ones(n, bool) if rte_threshold is None else t < rte_threshold
            e = np.where(other, r, np.nan)
        return (e[None, :] < x[:, None]).sum(1) / n


# ---------------------------------------------------------------------------- confidence
def auroc(score: object, positive: object) -> float:
    """Area under the ROC curve of ``score`` (N,) for the (N,) bool labels ``positive``: the
    probability that a random positive scores above a random negative, ties counting half
    (the Mann-Whitney statistic). NaN without a positive or without a negative."""
    s = np.asarray(score, dtype=np.float64).ravel()
    y = np.asarray(positive, dtype=bool).ravel()
    if s.shape != y.shape:
        raise ValueError(f"score and positive must have the same length, got {s.shape} and {y.shape}")
    pos, neg = s[y], s[~y]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    order = np.argsort(np.concatenate([pos, neg]), kind="mergesort")
    ranks = np.empty(len(order), dtype=np.float64)
    allv = np.concatenate([pos, neg])[order]
    # average ranks of ties
    i = 0
    while i < len(allv):
        j = i
        while j + 1 < len(allv) and allv[j + 1] == allv[i]:
            j += 1
        ranks[order[i:j + 1]] = 0.5 * (i + j) + 1.0
        i = j + 1
    r_pos = ranks[: len(pos)].sum()
    return float((r_pos - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


@dataclass(frozen=True)
class ConfidenceSummary:
    """How well a method's confidence tells its successes from its failures.

    Attributes:
        auroc: of the confidence against success (NaN without a success or without a failure).
        accepted: the share of all pairs accepted.
        accepted_successes: the share of the successful pairs accepted (NaN without one).
        accepted_failures: the share of the failed pairs accepted (NaN without one).
        successes, failures: their counts.
    """

    auroc: float
    accepted: float
    accepted_successes: float
    accepted_failures: float
    successes: int
    failures: int

    def to_dict(self) -> dict:
        """JSON-ready (NaN becomes None)."""
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in asdict(self).items()}

    def format(self) -> str:
        def pct(x: float) -> str:
            return "n/a" if math.isnan(x) else f"{100 * x:.1f} %"

        au = "n/a" if math.isnan(self.auroc) else f"{self.auroc:.3f}"
        return (f"confidence: AUROC {au}; accepted {pct(self.accepted)} of all pairs, "
                f"{pct(self.accepted_successes)} of the {self.successes} successes, "
                f"{pct(self.accepted_failures)} of the {self.failures} failures")


def summarize_confidence(confidence: object, accepted: object, success: object) -> ConfidenceSummary:
    """The :class:`ConfidenceSummary` of (N,) confidences, (N,) bool acceptances and (N,) bool successes."""
    c = np.asarray(confidence, dtype=np.float64).ravel()
    a = np.asarray(accepted, dtype=bool).ravel()
    y = np.asarray(success, dtype=bool).ravel()
    if not (c.shape == a.shape == y.shape):
        raise ValueError(f"confidence, accepted and success must have the same length, got {c.shape}, {a.shape}, {y.shape}")

    def share(m: np.ndarray) -> float:
        return float(a[m].mean()) if m.any() else float("nan")

    return ConfidenceSummary(auroc(c, y), float(a.mean()) if len(a) else float("nan"), share(y), share(~y),
                             int(y.sum()), int((~y).sum()))
