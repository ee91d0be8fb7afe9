"""Registration metrics on hand-computed cases: RTE / RRE, RR over N, success vs all means, thresholds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidarreg.evaluation.metrics import (
    per_sequence_summaries,
    recall_curve,
    registration_errors,
    success_mask,
    summarize,
)


def _T(yaw_deg: float = 0.0, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    a = math.radians(yaw_deg)
    T = np.eye(4)
    T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    T[:3, 3] = t
    return T


def test_registration_errors_hand_cases():
    gt = np.stack([_T(), _T(), _T(30.0, (1, 2, 3)), _T(179.0)])
    pred = np.stack([_T(0.0, (3.0, 4.0, 0.0)), _T(90.0), _T(40.0, (1, 2, 4)), _T(-179.0)])
    e_t, e_r = registration_errors(pred, gt)
    np.testing.assert_allclose(e_t, [5.0, 0.0, 1.0, 0.0], atol=1e-12)
    # geodesic angle: 90, 10, and 179 vs -179 is 2 degrees apart (not 358)
    np.testing.assert_allclose(e_r, [0.0, 90.0, 10.0, 2.0], atol=1e-9)
    # a single (4, 4) pair broadcasts
    t1, r1 = registration_errors(_T(3.0), _T())
    assert t1.shape == (1,) and abs(r1[0] - 3.0) < 1e-9


def test_registration_errors_non_finite_estimate_is_nan():
    bad = np.full((4, 4), np.nan)
    e_t, e_r = registration_errors(np.stack([bad, _T()]), np.stack([_T(), _T()]))
    assert np.isnan(e_t[0]) and np.isnan(e_r[0]) and e_t[1] == 0 and e_r[1] == 0


def test_registration_errors_bad_shapes():
    with pytest.raises(ValueError, match="T_pred"):
        registration_errors(np.eye(3), np.eye(4))


def test_summary_rr_over_n_and_both_kinds_of_means():
    rte = [0.5, 1.0, 3.0, 1.5]
    rre = [1.0, 2.0, 1.0, 6.0]
    s = summarize(rte, rre)
    # pairs 0, 1 succeed; 2 fails on RTE, 3 on RRE
    assert s.pairs == 4 and s.successes == 2 and s.invalid == 0
    assert s.rr == 0.5  # 2 / 4, not 2 / 3 (the reference code's N - 1)
    assert s.rte_mean_success == pytest.approx(0.75) and s.rte_std_success == pytest.approx(0.25)
    assert s.rre_mean_success == pytest.approx(1.5) and s.rre_std_success == pytest.approx(0.5)
    assert s.rte_mean_all == pytest.approx(1.5)
    assert s.rte_std_all == pytest.approx(math.sqrt(((-1) ** 2 + 0.5**2 + 1.5**2 + 0) / 4))
    assert s.rre_mean_all == pytest.approx(2.5)
    assert s.rre_std_all == pytest.approx(math.sqrt((1.5**2 + 0.5**2 + 1.5**2 + 3.5**2) / 4))
    assert s.rte_median_all == pytest.approx(1.25) and s.rre_median_all == pytest.approx(1.5)
    d = s.to_dict()
    assert d["rr"] == 0.5 and d["rte_mean_success"] == pytest.approx(0.75) and d["rte_mean_all"] == pytest.approx(1.5)
    assert "RR" in s.format() and "over all pairs" in s.format()


def test_thresholds_are_strict_and_parameters():
    rte = [2.0, 1.999, 0.1]
    rre = [0.1, 0.1, 5.0]
    np.testing.assert_array_equal(success_mask(rte, rre), [False, True, False])
    assert summarize(rte, rre).rr == pytest.approx(1 / 3)
    s = summarize(rte, rre, rte_threshold=2.5, rre_threshold=5.5)
    assert s.successes == 3 and s.rr == 1.0 and s.rte_threshold == 2.5 and s.rre_threshold == 5.5
    s = summarize(rte, rre, rte_threshold=0.5)
    assert s.successes == 0 and s.rr == 0.0
    assert math.isnan(s.rte_mean_success) and s.to_dict()["rte_mean_success"] is None
    with pytest.raises(ValueError, match="rte_threshold"):
        summarize(rte, rre, rte_threshold=0)
    with pytest.raises(ValueError, match="same length"):
        summarize([1.0], [1.0, 2.0])


def test_invalid_pairs_count_in_n_but_not_in_means():
    s = summarize([0.1, np.nan, 0.3], [1.0, np.nan, 1.0])
    assert s.pairs == 3 and s.invalid == 1 and s.successes == 2
    assert s.rr == pytest.approx(2 / 3)
    assert s.rte_mean_all == pytest.approx(0.2)


def test_empty_summary_is_nan_not_an_error():
    s = summarize([], [])
    assert s.pairs == 0 and math.isnan(s.rr) and s.to_dict()["rr"] is None


def test_per_sequence_rows():
    rows = per_sequence_summaries(["08", "08", 9, "10"], [0.1, 3.0, 0.2, 0.3], [1.0, 1.0, 6.0, 1.0])
    assert list(rows) == ["08", "9", "10"]
    assert rows["08"].pairs == 2 and rows["08"].rr == 0.5
    assert rows["9"].rr == 0.0 and rows["10"].rr == 1.0
    with pytest.raises(ValueError, match="labels"):
        per_sequence_summaries(["a"], [0.1, 0.2], [1.0, 1.0])


def test_recall_curves():
    rte = np.array([0.1, 0.5, 1.0, 1.9, 3.0])
    rre = np.array([0.5, 6.0, 2.0, 4.9, 1.0])
    x = [0.0, 0.2, 1.0, 1.5, 2.0, 10.0]
    # RTE curve with RRE < 5: pairs 0, 2, 3, 4 qualify (RTE 0.1, 1.0, 1.9, 3.0); "<" is strict
    np.testing.assert_allclose(recall_curve(rte, rre, x), np.array([0, 1, 1, 2, 3, 4]) / 5)
    # the curve at the default threshold is the RR
    assert recall_curve(rte, rre, [2.0])[0] == summarize(rte, rre).rr
    assert recall_curve(rte, rre, [5.0], vary="rre")[0] == summarize(rte, rre).rr
    # one criterion alone
    np.testing.assert_allclose(recall_curve(rte, rre, [10.0], rre_threshold=None), [1.0])
    np.testing.assert_allclose(recall_curve(rte, rre, [1.0, 5.0], vary="rre", rte_threshold=None), [0.2, 0.8])
    with pytest.raises(ValueError, match="vary"):
        recall_curve(rte, rre, x, vary="rtx")


def test_recall_curve_plot_writes_a_png(tmp_path):
    from lidarreg.evaluation.plots import plot_recall_curves

    rng = np.random.default_rng(0)
    out = plot_recall_curves(
        {"a": (rng.uniform(0, 3, 50), rng.uniform(0, 8, 50)), "b": (rng.uniform(0, 1, 50), rng.uniform(0, 2, 50))},
        tmp_path / "sub" / "recall.png",
        title="test",
    )
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
