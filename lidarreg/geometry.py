"""Quaternions, SE(3) and registration errors (RegFormer++ Sec. 3.7 and Sec. 4.1).

Conventions (``docs/conventions.md``):

* quaternions are ``(w, x, y, z)``, scalar first, shape ``(..., 4)``;
* a pose ``(q, t)`` maps source points into the target frame, ``p_t = R(q) p_s + t``,
  and its 4x4 matrix is ``[[R, t], [0, 1]]``;
* every function is batched over leading dimensions (which broadcast), differentiable,
  follows its inputs' device and dtype, and is accurate in float32 near the identity and
  near 180 degrees.

The refiner update of Eq. 16-17, ``q' = dq q`` and ``[0, t'] = dq [0, t] dq^-1 + [0, dt]``,
is :func:`compose_qt`; it is the SE(3) composition ``T(dq, dt) @ T(q, t)``.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "as_transforms",
    "compose_qt",
    "matrix_to_quat",
    "quat_conj",
    "quat_identity",
    "quat_inv",
    "quat_mul",
    "quat_normalize",
    "quat_rotate",
    "quat_to_matrix",
    "rre_deg",
    "rte",
    "se3_compose",
    "se3_from_qt",
    "se3_inverse",
    "se3_to_qt",
    "transform_points",
]

_FLOATS = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def as_transforms(T: object, name: str = "T") -> np.ndarray:
    """A (4, 4) or (N, 4, 4) array-like of transforms as a float64 numpy array of shape (N, 4, 4).

    Raises:
        ValueError: another shape (the message names ``name``).
    """
    a = np.asarray(T, dtype=np.float64)
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or a.shape[1:] != (4, 4):
        raise ValueError(f"{name}: expected a (4, 4) or (N, 4, 4) transform array, got shape {a.shape}")
    return a


def _check(name: str, x: object, shape: str, *, last: int | None = None, min_dim: int = 1,
           last2: tuple[int, int] | None = None) -> Tensor:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape {shape}, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor of shape {shape}, got {x.dtype}")
    if x.dim() < min_dim:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(x.shape)}")
    if last is not None and x.shape[-1] != last:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(x.shape)}")
    if last2 is not None and tuple(x.shape[-2:]) != last2:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(x.shape)}")
    return x


def _safe_norm(x: Tensor, dim: int = -1, keepdim: bool = False) -> Tensor:
    """Euclidean norm with a zero (not NaN) gradient at the origin."""
    n2 = (x * x).sum(dim, keepdim=keepdim)
    pos = n2 > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, n2, torch.ones_like(n2))), torch.zeros_like(n2))


# --------------------------------------------------------------------------- quaternions
def quat_identity(*shape: int, dtype: torch.dtype | None = None, device=None) -> Tensor:
    """The identity quaternion ``(1, 0, 0, 0)`` of shape ``(*shape, 4)``."""
    q = torch.zeros(*shape, 4, dtype=dtype, device=device)
    q[..., 0] = 1
    return q


def quat_mul(q1: Tensor, q2: Tensor) -> Tensor:
    """Hamilton product ``q1 ⊗ q2``.

    Args:
        q1: (..., 4) (w, x, y, z).
        q2: (..., 4); leading dimensions broadcast against ``q1``.

    Returns:
        (..., 4); ``R(q1 ⊗ q2) = R(q1) R(q2)`` for unit quaternions.
    """
    _check("q1", q1, "(..., 4)", last=4)
    _check("q2", q2, "(..., 4)", last=4)
    w1, x1, y1, z1 = q1.unbind(-1)
    w2, x2, y2, z2 = q2.unbind(-1)
    return torch.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        -1,
    )


def quat_conj(q: Tensor) -> Tensor:
    """Conjugate ``(w, -x, -y, -z)`` of (..., 4) quaternions."""
    _check("q", q, "(..., 4)", last=4)
    return torch.cat([q[..., :1], -q[..., 1:]], -1)


def quat_inv(q: Tensor) -> Tensor:
    """Inverse ``conj(q) / |q|^2`` of (..., 4) non-zero quaternions (the conjugate for unit ones)."""
    _check("q", q, "(..., 4)", last=4)
    return quat_conj(q) / (q * q).sum(-1, keepdim=True)


def quat_normalize(q: Tensor, eps: float = 1e-12) -> Tensor:
    """Unit quaternions ``q / |q|``; a norm at or below ``eps`` gives the identity.

    Args:
        q: (..., 4).
        eps: norms ``<= eps`` are treated as zero: the result is ``(1, 0, 0, 0)`` with a
            zero gradient (finite, never NaN).

    Returns:
        (..., 4) unit quaternions (the sign is kept: no ``w >= 0`` canonicalisation).
    """
    _check("q", q, "(..., 4)", last=4)
    if not eps >= 0:
        raise ValueError(f"eps must be >= 0, got {eps}")
    n2 = (q * q).sum(-1, keepdim=True)
    ok = n2 > eps * eps
    ident = torch.zeros_like(q)
    ident[..., 0] = 1
    qs = torch.where(ok, q, ident)
    return qs * torch.rsqrt(torch.where(ok, n2, torch.ones_like(n2)))


def quat_rotate(q: Tensor, p: Tensor) -> Tensor:
    """Rotate points: ``q ⊗ [0, p] ⊗ q^-1``.

    Computed as ``p + (w t + u x t) / |q|^2`` with ``u = (x, y, z)``, ``t = 2 u x p``, which
    equals the sandwich product for any non-zero ``q`` (the rotation of ``q / |q|``).

    Args:
        q: (..., 4) rotation(s), one per point set.
        p: (..., N, 3) points; ``q``'s leading dimensions broadcast against ``p``'s.

    Returns:
        (..., N, 3) rotated points.
    """
    _check("q", q, "(..., 4)", last=4)
    _check("p", p, "(..., N, 3)", last=3, min_dim=2)
    if q.dtype != p.dtype:  # e.g. float32 poses on autocast features
        dtype = torch.promote_types(q.dtype, p.dtype)
        q, p = q.to(dtype), p.to(dtype)
    q = q.unsqueeze(-2)  # (..., 1, 4): one rotation for all N points
    w, u = q[..., :1], q[..., 1:]
    n2 = (q * q).sum(-1, keepdim=True)
    shape = torch.broadcast_shapes(u.shape, p.shape)
    u = u.expand(shape)
    t = 2.0 * torch.linalg.cross(u, p.expand(shape), dim=-1)
    return p + (w * t + torch.linalg.cross(u, t, dim=-1)) / n2


def quat_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrices of (..., 4) non-zero quaternions (normalised implicitly) -> (..., 3, 3)."""
    _check("q", q, "(..., 4)", last=4)
    w, x, y, z = q.unbind(-1)
    s = 2.0 / (q * q).sum(-1)
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz = s * x * y, s * x * z, s * y * z
    wx, wy, wz = s * w * x, s * w * y, s * w * z
    R = torch.stack(
        [
            1 - (yy + zz), xy - wz, xz + wy,
            xy + wz, 1 - (xx + zz), yz - wx,
            xz - wy, yz + wx, 1 - (xx + yy),
        ],
        -1,
    )
    return R.reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(R: Tensor) -> Tensor:
    """Unit quaternions of (..., 3, 3) rotation matrices, with ``w >= 0``.

    Shepperd's method: of the four expressions ``4w^2 = 1 + tr``, ``4x^2 = 1 + 2 R00 - tr``,
    ``4y^2 = 1 + 2 R11 - tr``, ``4z^2 = 1 + 2 R22 - tr``, the largest gives one component
    by a square root far from zero, and the other three follow from the off-diagonal sums
    and differences divided by it. This is accurate everywhere, including 180 degrees
    (``w = 0``), where methods based on ``1 + tr`` alone lose all precision. The result is
    normalised (so slightly non-orthogonal input is tolerated) and its sign chosen so
    that ``w >= 0``; at exactly 180 degrees both signs have ``w = 0`` and the one
    Shepperd's branch produces is returned.

    Args:
        R: (..., 3, 3).

    Returns:
        (..., 4) (w, x, y, z).
    """
    _check("R", R, "(..., 3, 3)", min_dim=2, last2=(3, 3))
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    # 4 * (component)^2 for w, x, y, z
    d = torch.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = d.argmax(-1, keepdim=True)
    # one candidate per branch, each scaled by 4 * component: (..., 4 branches, 4 components)
    cand = torch.stack(
        [
            torch.stack([d[..., 0], m21 - m12, m02 - m20, m10 - m01], -1),
            torch.stack([m21 - m12, d[..., 1], m10 + m01, m02 + m20], -1),
            torch.stack([m02 - m20, m10 + m01, d[..., 2], m12 + m21], -1),
            torch.stack([m10 - m01, m02 + m20, m12 + m21, d[..., 3]], -1),
        ],
        -2,
    )
    idx = best.unsqueeze(-1).expand(*best.shape[:-1], 1, 4)
    q = cand.gather(-2, idx).squeeze(-2)
    # the chosen candidate is 4 c q with c >= 1/2 the largest |component|: normalise
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


# --------------------------------------------------------------------------------- SE(3)
def se3_from_qt(q: Tensor, t: Tensor) -> Tensor:
    """4x4 poses ``[[R(q), t], [0, 1]]`` from (..., 4) quaternions and (..., 3) translations."""
    _check("q", q, "(..., 4)", last=4)
    _check("t", t, "(..., 3)", last=3)
    R = quat_to_matrix(q)
    lead = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    R = R.expand(*lead, 3, 3)
    t = t.expand(*lead, 3)
    top = torch.cat([R, t.unsqueeze(-1)], -1)
    bottom = torch.zeros(*lead, 1, 4, dtype=top.dtype, device=top.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], -2)


def se3_to_qt(T: Tensor) -> tuple[Tensor, Tensor]:
    """(q (..., 4) with w >= 0, t (..., 3)) of (..., 4, 4) poses."""
    _check("T", T, "(..., 4, 4)", min_dim=2, last2=(4, 4))
    return matrix_to_quat(T[..., :3, :3]), T[..., :3, 3]


def se3_compose(A: Tensor, B: Tensor) -> Tensor:
    """``A ∘ B = A @ B`` of (..., 4, 4) poses: first B, then A."""
    _check("A", A, "(..., 4, 4)", min_dim=2, last2=(4, 4))
    _check("B", B, "(..., 4, 4)", min_dim=2, last2=(4, 4))
    return A @ B


def se3_inverse(T: Tensor) -> Tensor:
    """Closed-form inverse ``[[R^T, -R^T t], [0, 1]]`` of (..., 4, 4) rigid poses."""
    _check("T", T, "(..., 4, 4)", min_dim=2, last2=(4, 4))
    Rt = T[..., :3, :3].transpose(-1, -2)
    t = -(Rt @ T[..., :3, 3:])
    top = torch.cat([Rt, t], -1)
    return torch.cat([top, T[..., 3:, :]], -2)


def transform_points(T: Tensor, p: Tensor) -> Tensor:
    """Apply (..., 4, 4) poses to (..., N, 3) points: ``R p + t`` -> (..., N, 3)."""
    _check("T", T, "(..., 4, 4)", min_dim=2, last2=(4, 4))
    _check("p", p, "(..., N, 3)", last=3, min_dim=2)
    return p @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


def compose_qt(dq: Tensor, dt: Tensor, q: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """The refiner update of RegFormer++ Eq. 16-17 (PWCLO-Net).

    ``q' = dq ⊗ q`` and ``[0, t'] = dq ⊗ [0, t] ⊗ dq^-1 + [0, dt]``: the residual pose
    ``(dq, dt)`` applied after the current one, i.e. ``T(q', t') = T(dq, dt) @ T(q, t)``.
    The product is not re-normalised (Eq. 16 as written); for unit inputs it is unit to
    rounding.

    Args:
        dq: (..., 4) residual rotation; dt: (..., 3) residual translation.
        q: (..., 4) current rotation; t: (..., 3) current translation.

    Returns:
        (q' (..., 4), t' (..., 3)).
    """
    _check("dq", dq, "(..., 4)", last=4)
    _check("dt", dt, "(..., 3)", last=3)
    _check("q", q, "(..., 4)", last=4)
    _check("t", t, "(..., 3)", last=3)
    q_new = quat_mul(dq, q)
    t_new = quat_rotate(dq, t.unsqueeze(-2)).squeeze(-2) + dt
    return q_new, t_new


# ---------------------------------------------------------------------------- errors
def rre_deg(R_pred: Tensor, R_gt: Tensor) -> Tensor:
    """Relative rotation error in degrees (RegFormer++ Eq. 21, DGR protocol).

    The geodesic angle ``arccos((tr(R_pred^T R_gt) - 1) / 2)``, computed as
    ``atan2(|v|, (tr - 1) / 2)`` where ``v`` is the axial vector of the skew part of
    ``M = R_pred^T R_gt`` (``|v| = sin(angle)``): unlike ``arccos`` of a clamped cosine it
    keeps full relative precision for tiny angles in float32 (arccos loses everything
    below ~0.03 degrees) and is exact at 180 degrees. Gradients are finite everywhere
    (zero at exactly zero error).

    Args:
        R_pred, R_gt: (..., 3, 3) rotations (leading dimensions broadcast).

    Returns:
        (...,) angles in [0, 180].
    """
    _check("R_pred", R_pred, "(..., 3, 3)", min_dim=2, last2=(3, 3))
    _check("R_gt", R_gt, "(..., 3, 3)", min_dim=2, last2=(3, 3))
    M = R_pred.transpose(-1, -2) @ R_gt
    v = torch.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1)
    sin = 0.5 * _safe_norm(v)
    cos = 0.5 * (M[..., 0, 0] + M[..., 1, 1] + M[..., 2, 2] - 1)
    return torch.atan2(sin, cos) * (180.0 / math.pi)


def rte(t_pred: Tensor, t_gt: Tensor) -> Tensor:
    """Relative translation error ``|t_pred - t_gt|_2`` of (..., 3) translations -> (...,).

    The gradient is zero (not NaN) where the error is exactly zero.
    """
    _check("t_pred", t_pred, "(..., 3)", last=3)
    _check("t_gt", t_gt, "(..., 3)", last=3)
    return _safe_norm(t_pred - t_gt)
