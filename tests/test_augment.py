"""Tests for lidarreg.data.augment: random source rotation and dropout with a consistent ground truth."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from lidarreg.data.augment import (
    KITTI_MAX_YAW_DEG,
    NUSCENES_MAX_YAW_DEG,
    augment_pair,
    euler_zyx_to_matrix,
    random_dropout_mask,
    random_rotation,
)


def make_pair(n: int = 2000, dtype=np.float64, seed: int = 0):
    rng = np.random.default_rng(seed)
    src = np.zeros((n, 5), dtype)
    src[:, :3] = rng.uniform(-40, 40, size=(n, 3))
    src[:, 3] = np.arange(n)  # an id channel: tells which points survived the dropout
    src[:, 4] = rng.random(n)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [5, 1, -2], degrees=True).as_matrix()
    T[:3, 3] = [-7.0, 0.2, 0.1]
    tgt = src.copy()
    tgt[:, :3] = src[:, :3] @ T[:3, :3].T + T[:3, 3]
    return src, tgt, T


def apply(T, p):
    return p[:, :3].astype(np.float64) @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]


@pytest.mark.parametrize("max_translation", [0.0, 2.0])
def test_ground_truth_stays_consistent(max_translation):
    src, tgt, T = make_pair()
    s2, t2, T2, A = augment_pair(src, tgt, T, np.random.default_rng(7), max_translation=max_translation,
                                 return_augmentation=True)  # fmt: skip
    ids = s2[:, 3].astype(int)
    assert 0 < len(ids) <= len(src) and np.all(np.diff(ids) > 0)
    # the augmented source, mapped by T', lands exactly where the original source, mapped by T, did
    np.testing.assert_allclose(apply(T2, s2), apply(T, src[ids]), rtol=0, atol=1e-11)
    np.testing.assert_allclose(apply(T2, s2), tgt[ids, :3], rtol=0, atol=1e-11)
    np.testing.assert_allclose(s2[:, :3], apply(A, src[ids]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(T2, T @ np.linalg.inv(A), atol=1e-14)
    assert np.array_equal(s2[:, 3:], src[ids, 3:])  # other channels untouched
    assert t2 is tgt  # the target is not touched
    assert not np.allclose(T2, T)
    if max_translation == 0:
        np.testing.assert_allclose(np.linalg.norm(s2[:, :3], axis=1), np.linalg.norm(src[ids, :3], axis=1), rtol=1e-13)
    else:
        assert np.all(np.abs(A[:3, 3]) <= 2.0) and np.any(A[:3, 3] != 0)


def test_float32_points_and_torch_tensors():
    src, tgt, T = make_pair(dtype=np.float32)
    s2, _, T2 = augment_pair(src, tgt, T.astype(np.float32), np.random.default_rng(3))
    assert s2.dtype == np.float32 and T2.dtype == np.float32
    ids = s2[:, 3].astype(int)
    np.testing.assert_allclose(apply(T2, s2), apply(T, src[ids]), atol=1e-4)
    g = torch.Generator().manual_seed(5)
    st, tt, Tt = augment_pair(torch.from_numpy(src), torch.from_numpy(tgt), torch.from_numpy(T), g)
    assert isinstance(st, torch.Tensor) and st.dtype == torch.float32 and Tt.dtype == torch.float64
    ids = st[:, 3].long().numpy()
    np.testing.assert_allclose(apply(Tt.numpy(), st.numpy()), apply(T, src[ids]), atol=1e-4)


def test_deterministic_with_seeded_generators():
    src, tgt, T = make_pair()
    a = augment_pair(src, tgt, T, np.random.default_rng(11))
    b = augment_pair(src, tgt, T, np.random.default_rng(11))
    c = augment_pair(src, tgt, T, np.random.default_rng(12))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[2], b[2])
    assert not np.array_equal(a[2], c[2])
    ta = augment_pair(src, tgt, T, torch.Generator().manual_seed(1))
    tb = augment_pair(src, tgt, T, torch.Generator().manual_seed(1))
    assert np.array_equal(ta[0], tb[0]) and np.array_equal(ta[2], tb[2])
    # the generator advances: two calls in a row differ
    rng = np.random.default_rng(0)
    assert not np.array_equal(augment_pair(src, tgt, T, rng)[2], augment_pair(src, tgt, T, rng)[2])


@pytest.mark.parametrize("max_yaw", [KITTI_MAX_YAW_DEG, NUSCENES_MAX_YAW_DEG])
def test_rotation_ranges(max_yaw):
    rng = np.random.default_rng(0)
    angles = np.array(
        [Rotation.from_matrix(random_rotation(rng, max_yaw_deg=max_yaw)).as_euler("ZYX", degrees=True) for _ in range(2000)]
    )
    yaw, pitch, roll = angles.T
    assert np.all(np.abs(yaw) <= max_yaw) and np.abs(yaw).max() > 0.95 * max_yaw
    assert abs(yaw.mean()) < 0.1 * max_yaw  # symmetric
    for a in (pitch, roll):
        assert np.all(np.abs(a) <= 1.0 + 1e-9) and np.abs(a).max() > 0.95
    R = euler_zyx_to_matrix(0.3, -0.01, 0.02)
    np.testing.assert_allclose(R, Rotation.from_euler("ZYX", [0.3, -0.01, 0.02]).as_matrix(), atol=1e-15)


def test_dropout():
    rng = np.random.default_rng(0)
    kept = np.array([random_dropout_mask(rng, 10_000, 0.1).mean() for _ in range(200)])
    assert kept.min() > 0.88 and kept.max() <= 1.0 and 0.93 < kept.mean() < 0.97  # ratio ~ U[0, 0.1)
    src, tgt, T = make_pair()
    s2, t2, _ = augment_pair(src, tgt, T, np.random.default_rng(1), max_dropout=0.0)
    assert len(s2) == len(src) and t2 is tgt
    s3, t3, T3 = augment_pair(src, tgt, T, np.random.default_rng(2), max_dropout=0.5, dropout_target=True)
    assert len(s3) < len(src) and len(t3) < len(tgt)
    assert np.array_equal(t3, tgt[np.isin(tgt[:, 3], t3[:, 3])])  # the target only loses points
    with pytest.raises(ValueError, match="max_dropout"):
        random_dropout_mask(rng, 10, 1.0)


def test_bad_inputs():
    src, tgt, T = make_pair(50)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="source"):
        augment_pair(src[:, :2], tgt, T, rng)
    with pytest.raises(ValueError, match="target"):
        augment_pair(src, [1, 2, 3], T, rng)
    with pytest.raises(ValueError, match="T"):
        augment_pair(src, tgt, np.eye(3), rng)
    with pytest.raises(TypeError, match="rng"):
        augment_pair(src, tgt, T, 42)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="max_yaw_deg"):
        augment_pair(src, tgt, T, rng, max_yaw_deg=-1)
