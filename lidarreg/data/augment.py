"""Training augmentation of registration pairs, with the ground truth kept consistent.

As in the training of the public RegFormer code (IRMVLab/RegFormer):
the **source** scan is rotated about its sensor origin by a random rotation
with yaw uniform in +-45 deg (nuScenes: +-30 deg, :data:`NUSCENES_MAX_YAW_DEG`)
and roll and pitch uniform in +-1 deg; then a random fraction of the points
is dropped. With ``A`` the augmentation (a rigid 4x4) and ``source' = A source``,
the ground truth becomes ``T' = T @ inv(A)``, so that
``T' source' = T source``: the augmented source lands exactly where the
original one did.

Randomness comes only from the ``rng`` argument (a ``numpy.random.Generator``
or a ``torch.Generator``): the same seed gives the same result.
"""

from __future__ import annotations

from typing import Any, TypeVar

import numpy as np
import torch

__all__ = [
    "KITTI_MAX_YAW_DEG",
    "NUSCENES_MAX_YAW_DEG",
    "augment_pair",
    "euler_zyx_to_matrix",
    "random_dropout_mask",
    "random_rotation",
]

#: yaw range of the reference training on KITTI (+- degrees)
KITTI_MAX_YAW_DEG = 45.0
#: yaw range of the reference training on nuScenes (+- degrees)
NUSCENES_MAX_YAW_DEG = 30.0

Points = TypeVar("Points", np.ndarray, torch.Tensor)
Rng = np.random.Generator | torch.Generator


def _uniform(rng: Rng, size: int) -> np.ndarray:
    """``size`` float64 draws from U[0, 1)."""
    if isinstance(rng, np.random.Generator):
        return rng.random(size)
    if isinstance(rng, torch.Generator):
        return torch.rand(size, generator=rng, dtype=torch.float64).numpy()
    raise TypeError(f"rng: expected a numpy.random.Generator or a torch.Generator, got {type(rng).__name__}")


def euler_zyx_to_matrix(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (radians), float64 (3, 3)."""
    cz, sz = np.cos(yaw), np.sin(yaw)
    cy, sy = np.cos(pitch), np.sin(pitch)
    cx, sx = np.cos(roll), np.sin(roll)
    Rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    return Rz @ Ry @ Rx


def random_rotation(rng: Rng, *, max_yaw_deg: float = KITTI_MAX_YAW_DEG, max_roll_pitch_deg: float = 1.0) -> np.ndarray:
    """A random (3, 3) rotation: yaw ~ U(+-max_yaw_deg), pitch, roll ~ U(+-max_roll_pitch_deg), ``Rz Ry Rx``."""
    if max_yaw_deg < 0 or max_roll_pitch_deg < 0:
        raise ValueError("max_yaw_deg and max_roll_pitch_deg must be >= 0")
    u = _uniform(rng, 3) * 2.0 - 1.0
    yaw, pitch, roll = np.radians(u * np.array([max_yaw_deg, max_roll_pitch_deg, max_roll_pitch_deg]))
    return euler_zyx_to_matrix(yaw, pitch, roll)


def random_dropout_mask(rng: Rng, n: int, max_dropout: float) -> np.ndarray:
    """(n,) bool keep-mask: a ratio r ~ U[0, max_dropout) is drawn, then each point is dropped with probability r."""
    if not 0.0 <= max_dropout < 1.0:
        raise ValueError(f"max_dropout: expected a fraction in [0, 1), got {max_dropout}")
    ratio = float(_uniform(rng, 1)[0]) * max_dropout
    return _uniform(rng, n) >= ratio


def _check_points(name: str, p: Any) -> None:
    if not isinstance(p, (np.ndarray, torch.Tensor)) or p.ndim != 2 or p.shape[1] < 3:
        shape = getattr(p, "shape", None)
        raise ValueError(f"{name}: expected an (N, >=3) numpy array or torch tensor, got {type(p).__name__} {shape}")


def _apply(points: Points, A: np.ndarray, keep: np.ndarray | None) -> Points:
    """``A`` applied to x, y, z (float64 math, dtype kept), then the keep-mask."""
    if isinstance(points, torch.Tensor):
        At = torch.as_tensor(A, dtype=torch.float64, device=points.device)
        xyz = points[:, :3].to(torch.float64) @ At[:3, :3].T + At[:3, 3]
        out = points.clone()
        out[:, :3] = xyz.to(points.dtype)
        if keep is not None:
            out = out[torch.as_tensor(keep, device=points.device)]
        return out
    out = points.copy()
    out[:, :3] = (points[:, :3].astype(np.float64) @ A[:3, :3].T + A[:3, 3]).astype(points.dtype)
    return out if keep is None else out[keep]


def augment_pair(
    source: Points,
    target: Points,
    T: np.ndarray | torch.Tensor,
    rng: Rng,
    *,
    max_yaw_deg: float = KITTI_MAX_YAW_DEG,
    max_roll_pitch_deg: float = 1.0,
    max_translation: float = 0.0,
    max_dropout: float = 0.1,
    dropout_target: bool = False,
    return_augmentation: bool = False,
) -> tuple[Points, Points, np.ndarray | torch.Tensor] | tuple[Points, Points, np.ndarray | torch.Tensor, np.ndarray]:
    """Randomly rotate (and optionally shift) the source, drop points, update the ground truth.

    Args:
        source, target: ``(N, C >= 3)`` points (numpy or torch; x, y, z first),
            each in its own scan frame.
        T: ``(4, 4)`` ground truth source -> target (``p_t = R p_s + t``).
        rng: ``numpy.random.Generator`` or ``torch.Generator`` (the only randomness).
        max_yaw_deg: yaw range, +- degrees (45; nuScenes 30, :data:`NUSCENES_MAX_YAW_DEG`).
        max_roll_pitch_deg: roll and pitch range, +- degrees (1).
        max_translation: each of x, y, z shifted by U(+-max_translation) metres (0: off, as the reference).
        max_dropout: a ratio ``r ~ U[0, max_dropout)`` is drawn per cloud and each
            point is dropped with probability ``r`` (0.1; 0 keeps every point).
        dropout_target: also drop target points (the target is never rotated).
        return_augmentation: also return the (4, 4) float64 augmentation ``A``.

    Returns:
        ``(source', target', T')`` (plus ``A``): ``source' = A source`` (x, y, z;
        the other channels are kept; the dtype is kept), ``target'`` is
        ``target`` (the same object unless ``dropout_target``), and
        ``T' = T @ inv(A)`` of ``T``'s type and dtype, so ``T' source' = T source``.

    The draws are made in this order: rotation (3), translation (3, only if
    ``max_translation > 0``), source dropout (1 + N, only if ``max_dropout > 0``),
    target dropout (1 + M, only if ``dropout_target``).
    """
    _check_points("source", source)
    _check_points("target", target)
    T_np = T.detach().cpu().numpy() if isinstance(T, torch.Tensor) else np.asarray(T)
    if T_np.shape != (4, 4):
        raise ValueError(f"T: expected shape (4, 4), got {T_np.shape}")
    if max_translation < 0:
        raise ValueError(f"max_translation: expected >= 0, got {max_translation}")
    A = np.eye(4)
    A[:3, :3] = random_rotation(rng, max_yaw_deg=max_yaw_deg, max_roll_pitch_deg=max_roll_pitch_deg)
    if max_translation > 0:
        A[:3, 3] = (_uniform(rng, 3) * 2.0 - 1.0) * max_translation
    keep_s = random_dropout_mask(rng, source.shape[0], max_dropout) if max_dropout > 0 else None
    keep_t = random_dropout_mask(rng, target.shape[0], max_dropout) if dropout_target and max_dropout > 0 else None
    A_inv = np.eye(4)
    A_inv[:3, :3] = A[:3, :3].T
    A_inv[:3, 3] = -A[:3, :3].T @ A[:3, 3]
    T_new = T_np.astype(np.float64) @ A_inv
    src_out = _apply(source, A, keep_s)
    if keep_t is None:
        tgt_out = target
    elif isinstance(target, torch.Tensor):
        tgt_out = target[torch.as_tensor(keep_t, device=target.device)]
    else:
        tgt_out = target[keep_t]
    if isinstance(T, torch.Tensor):
        T_out: np.ndarray | torch.Tensor = torch.as_tensor(T_new, dtype=T.dtype, device=T.device)
    else:
        T_out = T_new.astype(T_np.dtype) if np.issubdtype(T_np.dtype, np.floating) else T_new
    if return_augmentation:
        return src_out, tgt_out, T_out, A
    return src_out, tgt_out, T_out
