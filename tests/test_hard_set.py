"""The hard validation set (lidarreg.evaluation.hard_set): its seeds are used for nothing else,
every kind of pair is there in both orders with its true pose, crops keep their share of the
azimuth, and the true pose lays the scans onto each other."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lidarreg.evaluation.hard_set import (CALIBRATION_SEEDS, FOURTH_TEST_SEEDS, SECOND_TEST_SEEDS, TEST_SEEDS,
                                         THIRD_TEST_SEEDS, hard_pairs)
from lidarreg.layers.confidence import DEFAULT_THRESHOLD, PoseConfidence


def test_the_sets_share_no_seed_with_each_other_or_with_the_other_drives():
    sets = [set(normal) | set(sparse)
            for normal, sparse in (CALIBRATION_SEEDS, TEST_SEEDS, SECOND_TEST_SEEDS, THIRD_TEST_SEEDS,
                                   FOURTH_TEST_SEEDS)]
    assert all(a.isdisjoint(b) for i, a in enumerate(sets) for b in sets[i + 1:])
    others = (set(range(2000, 2010)) | set(range(1000, 1005))  # validation, card and demo
              | {4242, 6200, 6500, 6600, 6700, 6800}  # the docs' drives
              | set(range(6010, 6018)) | set(range(7400, 7420))  # the far search's later and development drives
              | {a + k for a in (8100, 8200, 8300) for k in range(11)})  # the confidence's development sets
    assert all(s.isdisjoint(others) for s in sets)


@pytest.fixture(scope="module")
def small_set():
    return hard_pairs(((7101, 7102), (7103,)), gaps=(10,))


def test_every_kind_in_both_orders_with_its_truth(small_set):
    kinds = [p.kind for p in small_set]
    assert {k: kinds.count(k) for k in set(kinds)} == {"gap-10": 8, "crop-half": 8, "cross": 8, "sparse-10": 4}
    for a, b in zip(small_set[0::2], small_set[1::2]):  # every pair is followed by its reverse
        assert a.kind == b.kind and (a.source is b.target or np.array_equal(a.source, b.target))
        if a.T is None:
            assert a.kind == "cross" and b.T is None
        else:
            np.testing.assert_allclose(a.T @ b.T, np.eye(4), atol=1e-9)
    assert all((p.T is None) == (p.kind == "cross") for p in small_set)


def test_crops_keep_their_share_of_the_azimuth(small_set):
    gap = {(p.seed, p.T.tobytes()): p for p in small_set if p.kind == "gap-10"}
    crops = [p for p in small_set if p.kind == "crop-half"]
    for p in crops[0::2]:  # the cropped source; the reverse has it as its target
        full = gap[(p.seed, p.T.tobytes())].source
        assert 0.35 < len(p.source) / len(full) < 0.65
        az = np.sort(np.arctan2(p.source[:, 1], p.source[:, 0]))
        largest_gap = max(np.diff(az).max(), 2 * np.pi - (az[-1] - az[0]))  # around the circle
        assert largest_gap > 0.9 * np.pi  # half of the circle is empty


def test_the_true_pose_lays_the_scans_onto_each_other(small_set):
    pc = PoseConfidence()
    ones = lambda x: torch.ones(x.shape[:2], dtype=torch.bool)  # noqa: E731
    for p in small_set:
        if p.kind not in ("gap-10", "sparse-10"):
            continue
        s, t = (torch.from_numpy(np.ascontiguousarray(x[:, :3])).float()[None] for x in (p.source, p.target))
        T = torch.from_numpy(p.T).float()[None]
        right = float(pc(s, ones(s), t, ones(t), T)[0])
        off = T.clone()
        off[0, 0, 3] += 8.0
        assert right > DEFAULT_THRESHOLD and right > 2 * float(pc(s, ones(s), t, ones(t), off)[0]), p.kind
