"""Pose from soft correspondences: a differentiable weighted Procrustes (Kabsch) solve.

An alternative to the regression head of RegFormer++ (Sec. 3.7): instead of regressing
``(q, t)`` from pooled motion embeddings, the pose is read from the network's own soft
correspondences, as in DCP, RPM-Net and GeoTransformer's local-to-global registration.
For source points ``x_i``, their soft matches ``y_i`` (e.g. ``sum_j T_ij y_j / sum_j T_ij``
with FeatureOT's transport plan ``T``) and confidence weights ``w_i >= 0``:

    R, t = argmin sum_i w_i || R x_i + t - y_i ||^2

solved in closed form (Kabsch / Umeyama without scale):

    x̄ = sum w x / sum w,   ȳ = sum w y / sum w
    H = sum_i w_i (x_i - x̄)(y_i - ȳ)^T = U S V^T
    R = V diag(1, 1, det(V U^T)) U^T,   t = ȳ - R x̄

The translation therefore comes from geometry: training only has to make the matches and
their weights right. The SVD's backward is the textbook one with its ``1 / (s_i^2 - s_j^2)``
terms regularised (:class:`_StableSVD`), so repeated singular values (planar or collinear
points, symmetric scenes) give finite gradients; with all-zero weights the result is the
identity. This head is not in the paper (``docs/procrustes.md``).
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor, nn

from ..geometry import matrix_to_quat
from .checks import check_distance
from .helpers import make_mlp, masked_softmax

__all__ = ["SOLVERS", "ProcrustesPoseHead", "point_to_plane_step", "soft_correspondences", "weighted_procrustes"]

#: the ways :class:`ProcrustesPoseHead` solves for the pose (``solver=...``)
SOLVERS = ("kabsch", "point_to_plane")


class _StableSVD(torch.autograd.Function):
    """SVD of (B, 3, 3) matrices with a backward that stays finite at repeated singular values.

    The backward is the standard one (Ionescu et al., ICCV 2015) for ``A = U S V^T``:
    ``dA = U [ (F ∘ (U^T dU - dU^T U)) S + diag(dS) + S (F ∘ (V^T dV - dV^T V)) ] V^T`` with
    ``F_ij = 1 / (s_j^2 - s_i^2)``, where ``F`` is replaced by
    ``(s_j^2 - s_i^2) / ((s_j^2 - s_i^2)^2 + eps)`` (equal to it away from degeneracy).
    """

    EPS = 1e-12

    @staticmethod
    def forward(ctx, A: Tensor):  # noqa: D102
        U, S, Vh = torch.linalg.svd(A)
        ctx.save_for_backward(U, S, Vh)
        return U, S, Vh

    @staticmethod
    def backward(ctx, gU: Tensor, gS: Tensor, gVh: Tensor):  # noqa: D102
        U, S, Vh = ctx.saved_tensors
        V = Vh.transpose(-1, -2)
        gU = torch.zeros_like(U) if gU is None else gU
        gS = torch.zeros_like(S) if gS is None else gS
        gV = torch.zeros_like(V) if gVh is None else gVh.transpose(-1, -2)
        s2 = S * S
        diff = s2[..., None, :] - s2[..., :, None]  # (i, j): s_j^2 - s_i^2
        F = diff / (diff * diff + _StableSVD.EPS)
        F = F - torch.diag_embed(torch.diagonal(F, dim1=-2, dim2=-1))
        Ut, Vt = U.transpose(-1, -2), V.transpose(-1, -2)
        J = F * (Ut @ gU - gU.transpose(-1, -2) @ U)
        K = F * (Vt @ gV - gV.transpose(-1, -2) @ V)
        Sd = torch.diag_embed(S)
        inner = J @ Sd + torch.diag_embed(gS) + Sd @ K
        return U @ inner @ Vt


def _point_weights(weight: Tensor | None, src: Tensor) -> Tensor:
    """The (B, N) weights of a solve on ``src`` (B, N, 3): ones where None, else checked."""
    B, N, _ = src.shape
    if weight is None:
        return torch.ones(B, N, dtype=src.dtype, device=src.device)
    if not isinstance(weight, Tensor) or weight.shape != (B, N):
        raise ValueError(f"weight must be a tensor of shape (B, N) = ({B}, {N}), got "
                         f"{tuple(getattr(weight, 'shape', ())) or type(weight).__name__}")
    return weight


def weighted_procrustes(src: Tensor, tgt: Tensor, weight: Tensor | None = None, *,
                        prior: float | Tensor = 0.0, eps: float = 1e-9) -> tuple[Tensor, Tensor]:
    """The rigid motion ``(R, t)`` minimising ``sum_i w_i |R src_i + t - tgt_i|^2 + prior |R - I|^2 / 2``.

    Args:
        src: (B, N, 3) source points.
        tgt: (B, N, 3) their correspondences (target frame).
        weight: (B, N) non-negative weights (None: uniform). Rows are normalised here;
            a batch element whose weights sum to (almost) zero gets the identity.
        prior: weight (m^2, a float or a scalar tensor) of a pull towards the identity
            rotation: ``prior * I`` is added to the (weight-normalised) cross-covariance, so
            correspondences that say little (a nearly uniform soft match gives a nearly zero
            covariance) give a rotation near the identity instead of an arbitrary one. 0: the
            plain Kabsch solve.
        eps: weight sum below which a batch element counts as empty.

    Returns:
        R (B, 3, 3) proper rotations (det +1) and t (B, 3), in the inputs' dtype. The solve
        runs in float64. Degenerate inputs (a single point, collinear points) give a finite
        result: the least-squares solution the SVD picks, never NaN.

    Raises:
        ValueError / TypeError: shapes, dtypes or negative weights that do not fit.
    """
    for name, x in (("src", src), ("tgt", tgt)):
        if not isinstance(x, Tensor) or not x.is_floating_point():
            raise TypeError(f"{name} must be a floating torch.Tensor of shape (B, N, 3), got "
                            f"{getattr(x, 'dtype', type(x).__name__)}")
        if x.ndim != 3 or x.shape[-1] != 3:
            raise ValueError(f"{name} must have shape (B, N, 3), got {tuple(x.shape)}")
    if src.shape != tgt.shape:
        raise ValueError(f"src and tgt must have the same shape (B, N, 3), got {tuple(src.shape)} and "
                         f"{tuple(tgt.shape)}")
    weight = _point_weights(weight, src)
    out_dtype = src.dtype
    x, y, w = src.double(), tgt.double(), weight.double()
    if not torch.compiler.is_compiling() and bool((w < 0).any()):
        raise ValueError("weight must be non-negative")
    total = w.sum(-1, keepdim=True)  # (B, 1)
    has = total > eps
    w = torch.where(has, w / torch.where(has, total, torch.ones_like(total)), torch.zeros_like(w))
    x_bar = (w[..., None] * x).sum(1)  # (B, 3)
    y_bar = (w[..., None] * y).sum(1)
    xc, yc = x - x_bar[:, None], y - y_bar[:, None]
    H = (w[..., None] * xc).transpose(1, 2) @ yc  # (B, 3, 3)
    # a tiny isotropic term keeps the SVD well defined for H = 0 (it picks R = I there)
    scale = H.detach().abs().amax(dim=(1, 2), keepdim=True).clamp_min(1.0)
    eye = torch.eye(3, dtype=H.dtype, device=H.device).expand(H.shape[0], 3, 3)
    prior = torch.as_tensor(prior, dtype=H.dtype, device=H.device).reshape(())
    H = H + (1e-12 * scale + prior) * eye
    U, _, Vh = _StableSVD.apply(H)
    V = Vh.transpose(1, 2)
    d = torch.det(V @ U.transpose(1, 2))
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), torch.sign(d) + (d == 0)], -1))
    R = V @ D @ U.transpose(1, 2)
    R = torch.where(has[..., None], R, eye)
    t = torch.where(has, y_bar - (R @ x_bar[..., None]).squeeze(-1), torch.zeros_like(y_bar))
    return R.to(out_dtype), t.to(out_dtype)


def point_to_plane_step(src: Tensor, tgt: Tensor, normal: Tensor, weight: Tensor | None = None, *,
                        damping: float = 1e-4, eps: float = 1e-9) -> tuple[Tensor, Tensor]:
    """One Gauss-Newton step of weighted point-to-plane alignment.

    Minimises ``sum_i w_i (n_i . (R src_i + t - tgt_i))^2`` linearised at ``R = I``
    (``R src ≈ src + omega x src``), solved for ``(omega, t)`` and mapped back with the
    exponential map, so ``R`` is a proper rotation::

        J_i = [src_i x n_i, n_i],   r_i = n_i . (tgt_i - src_i)
        (sum_i w_i J_i^T J_i + lambda I) [omega; t] = sum_i w_i r_i J_i^T

    with the weights normalised to sum 1 and the Levenberg damping ``lambda = damping *
    trace / 6`` (directions no plane constrains, a corridor's length, do not move).
    Differentiable in ``src``, ``tgt`` and ``weight`` (the normals are constants).

    Args:
        src: (B, N, 3) points.
        tgt: (B, N, 3) points on their planes (matches).
        normal: (B, N, 3) unit normals of the planes (sign arbitrary).
        weight: (B, N) non-negative weights (None: uniform); an element whose weights sum
            to (almost) zero gets the identity.
        damping: relative Levenberg damping (>= 0).
        eps: weight sum below which a batch element counts as empty.

    Returns:
        R (B, 3, 3), t (B, 3) in the inputs' dtype (solved in float64).
    """
    for name, x in (("src", src), ("tgt", tgt), ("normal", normal)):
        if not isinstance(x, Tensor) or not x.is_floating_point() or x.ndim != 3 or x.shape[-1] != 3:
            raise ValueError(f"{name} must be a floating tensor of shape (B, N, 3), got "
                             f"{tuple(getattr(x, 'shape', ())) or type(x).__name__}")
    if not (src.shape == tgt.shape == normal.shape):
        raise ValueError(f"src, tgt and normal must have the same shape (B, N, 3), got {tuple(src.shape)}, "
                         f"{tuple(tgt.shape)} and {tuple(normal.shape)}")
    weight = _point_weights(weight, src)
    if not damping >= 0:
        raise ValueError(f"damping must be >= 0, got {damping!r}")
    out_dtype = src.dtype
    x, y, n, w = src.double(), tgt.double(), normal.detach().double(), weight.double()
    if not torch.compiler.is_compiling() and bool((w < 0).any()):
        raise ValueError("weight must be non-negative")
    total = w.sum(-1, keepdim=True)
    has = total > eps
    w = torch.where(has, w / torch.where(has, total, torch.ones_like(total)), torch.zeros_like(w))
    r = ((y - x) * n).sum(-1)  # (B, N)
    J = torch.cat([torch.cross(x, n, dim=-1), n], -1)  # (B, N, 6)
    A = (J * w.unsqueeze(-1)).transpose(1, 2) @ J
    eye6 = torch.eye(6, dtype=A.dtype, device=A.device)
    lam = damping * torch.diagonal(A, dim1=-2, dim2=-1).sum(-1) / 6 + 1e-12
    A = A + lam[:, None, None] * eye6
    b = (J * (w * r).unsqueeze(-1)).sum(1)
    xi = torch.linalg.solve(A, b.unsqueeze(-1)).squeeze(-1)
    xi = torch.where(has, xi, torch.zeros_like(xi))
    R = _so3_exp(xi[:, :3])
    return R.to(out_dtype), xi[:, 3:].to(out_dtype)


def _so3_exp(omega: Tensor) -> Tensor:
    """Rodrigues: (B, 3) axis-angle -> (B, 3, 3) rotation (finite gradient at 0)."""
    theta2 = (omega * omega).sum(-1)
    small = theta2 < 1e-12
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / torch.where(small, torch.ones_like(theta2), theta2))
    zero = torch.zeros_like(omega[:, 0])
    K = torch.stack([zero, -omega[:, 2], omega[:, 1], omega[:, 2], zero, -omega[:, 0],
                     -omega[:, 1], omega[:, 0], zero], -1).reshape(-1, 3, 3)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand_as(K)
    return eye + a[:, None, None] * K + b[:, None, None] * (K @ K)


def soft_correspondences(plan: Tensor, tgt_xyz: Tensor) -> tuple[Tensor, Tensor]:
    """Soft matches and their mass from a (transport or attention) plan.

    Args:
        plan: (B, n, m) non-negative weights of source ``i`` towards target ``j`` (rows need
            not be normalised; FeatureOT's plan has row sums ``1 / n_valid``).
        tgt_xyz: (B, m, 3) target points.

    Returns:
        corr (B, n, 3): ``sum_j plan_ij y_j / sum_j plan_ij`` (0 for an empty row), and
        mass (B, n): the row sums ``sum_j plan_ij``.
    """
    if plan.ndim != 3 or tgt_xyz.ndim != 3 or plan.shape[0] != tgt_xyz.shape[0] or plan.shape[2] != tgt_xyz.shape[1]:
        raise ValueError(f"plan must be (B, n, m) and tgt_xyz (B, m, 3) with the same B and m, got "
                         f"{tuple(plan.shape)} and {tuple(tgt_xyz.shape)}")
    mass = plan.sum(-1)
    corr = (plan @ tgt_xyz.to(plan.dtype)) / torch.where(mass > 0, mass, torch.ones_like(mass))[..., None]
    return corr, mass


class ProcrustesPoseHead(nn.Module):
    """Initial pose from soft correspondences: learned confidences + weighted Procrustes.

    A drop-in alternative to :class:`lidarreg.PoseHead` at the coarsest level (it returns
    the same ``(q, t, logits)``, so :class:`lidarreg.PWCPoseRefiner` refines its pose and
    uses its logits as the embedding mask, as it does for the regression head):

    * ``logits = MLP(ME ⊕ F)`` (as Eq. 13, one logit per embedding channel);
    * the confidence of point ``i``: ``c_i = softmax_i(FC(LN(logits_i))) · m_i`` (``LN``: a layer
      norm without parameters, so that FC's steps do not scale with the logits), with ``m_i``
      the mass of its soft match (0 for invalid points), renormalised;
    * ``R, t = weighted_procrustes(x, y, c, prior=exp(log_prior))``, ``q = quat(R)``: a learned
      pull towards the identity rotation (initially 1 m^2) keeps the pose of uninformative
      correspondences (an untrained network's nearly uniform plan) near the identity.
      With ``solver="point_to_plane"`` (matches that lie on planes with known normals, as the
      refiner's): one damped Gauss-Newton step of point-to-plane alignment instead
      (:func:`point_to_plane_step`), which moves along every constrained direction at once;
      its damping replaces ``log_prior``, which this solver does not have.
    * with ``area_range`` (metres): each confidence is also multiplied by ``min(|x_i|,
      area_range)^2 / area_range^2``, the surface the point's pixel covers (a pixel of a
      spinning scanner grows with the square of the range): an object next to the sensor
      fills many pixels but little of the scene.
    * with ``robust_scale`` (metres): each confidence is multiplied by the Geman-McClure weight
      ``(1 + (r_i / sigma)^2)^-2`` of its residual along the normal ``r_i = n_i . (y_i -
      x_i)`` (no gradient through ``r_i``), with a learned ``sigma = exp(log_sigma)``: matches
      far off their plane (occlusions, moving objects, wrong neighbours) weigh little.

    Args:
        me_channels: channels of the motion embedding ``ME``.
        feat_channels: channels of the per-point features ``F`` (0 for none).
        mlp: widths of the logit MLP; the last must equal ``me_channels``.
        negative_slope: LeakyReLU slope.
        solver: ``"kabsch"`` or ``"point_to_plane"`` (:data:`SOLVERS`; the latter needs
            ``normal`` in ``forward``).
        robust_scale: initial ``sigma`` of the robust weights (metres; needs ``normal``), or
            None for none.
        area_range: range (metres) from which on a pixel's surface counts fully, or None
            (every point alike).

    Shapes (``forward``):
        me (B, N, C_me); feat (B, N, C_f) or None; mask (B, N) bool;
        src_xyz (B, N, 3) the source points; corr (B, N, 3) their soft matches in the
        target frame; mass (B, N) the mass of each match (None: 1 at valid points);
        normal (B, N, 3) the normals of the matches' planes (for ``solver="point_to_plane"``
        and ``robust_scale``).
        Returns q (B, 4) unit (w, x, y, z) with w >= 0, t (B, 3); with
        ``return_logits=True`` also the logits (B, N, C_me), 0 at invalid points, and
        with ``return_weights=True`` the confidences (B, N) last.
    """

    def __init__(self, me_channels: int, feat_channels: int, mlp: Sequence[int] = (128, 64), *,
                 negative_slope: float = 0.1, solver: str = "kabsch", robust_scale: float | None = None,
                 area_range: float | None = None) -> None:
        super().__init__()
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(map(repr, SOLVERS))}, got {solver!r}")
        if robust_scale is not None and not (isinstance(robust_scale, (int, float)) and robust_scale > 0):
            raise ValueError(f"robust_scale must be a positive number (metres) or None, got {robust_scale!r}")
        self.solver = solver
        self.robust = robust_scale is not None
        self.area_range = check_distance(area_range, "area_range")
        if self.robust:
            self.log_sigma = nn.Parameter(torch.tensor(math.log(float(robust_scale))))
        widths = tuple(int(v) for v in mlp)
        if not widths or widths[-1] != me_channels:
            raise ValueError(f"mlp must end with me_channels={me_channels}, got mlp={widths}")
        if feat_channels < 0:
            raise ValueError(f"feat_channels must be >= 0, got {feat_channels}")
        self.me_channels, self.feat_channels = int(me_channels), int(feat_channels)
        self.logit_mlp = make_mlp(me_channels + feat_channels, widths, last_activation=False,
                                  negative_slope=negative_slope)
        self.confidence = nn.Linear(me_channels, 1)
        if solver == "kabsch":  # the point-to-plane step has its own damping instead
            self.log_prior = nn.Parameter(torch.zeros(()))
        with torch.no_grad():  # start from uniform confidences
            self.confidence.weight.zero_()
            self.confidence.bias.zero_()

    def extra_repr(self) -> str:
        return (f"me_channels={self.me_channels}, feat_channels={self.feat_channels}, solver={self.solver!r}, "
                f"robust={self.robust}, area_range={self.area_range}")

    def forward(self, me: Tensor, feat: Tensor | None, mask: Tensor, src_xyz: Tensor, corr: Tensor,
                mass: Tensor | None = None, *, normal: Tensor | None = None, return_logits: bool = False,
                return_weights: bool = False):
        if me.ndim != 3 or me.shape[-1] != self.me_channels:
            raise ValueError(f"me must have shape (B, N, {self.me_channels}), got {tuple(me.shape)}")
        B, N, _ = me.shape
        if mask.shape != (B, N) or mask.dtype != torch.bool:
            raise ValueError(f"mask must be a bool tensor of shape ({B}, {N}), got {mask.dtype} {tuple(mask.shape)}")
        for name, x in (("src_xyz", src_xyz), ("corr", corr)):
            if x.shape != (B, N, 3):
                raise ValueError(f"{name} must have shape ({B}, {N}, 3), got {tuple(x.shape)}")
        valid = mask[..., None]
        zero = torch.zeros((), dtype=me.dtype, device=me.device)
        x = torch.where(valid, me, zero)
        if self.feat_channels:
            if feat is None or feat.shape != (B, N, self.feat_channels):
                raise ValueError(f"feat must have shape ({B}, {N}, {self.feat_channels}), got "
                                 f"{None if feat is None else tuple(feat.shape)}")
            x = torch.cat([x, torch.where(valid, feat, zero)], -1)
        logits = torch.where(valid, self.logit_mlp(x), zero)
        # the confidence reads the logits normalised per point: its step sizes do not depend on
        # their scale (logits of a head trained for regression reach tens)
        normed = nn.functional.layer_norm(logits, (self.me_channels,))
        conf = masked_softmax(self.confidence(normed).squeeze(-1).float(), mask, dim=1)
        if mass is not None:
            conf = conf * mass.to(conf.dtype).clamp_min(0)
        if (self.solver == "point_to_plane" or self.robust) and (normal is None or normal.shape != (B, N, 3)):
            raise ValueError(f"normal of shape ({B}, {N}, 3) is needed (solver={self.solver!r}, robust={self.robust}), "
                             f"got {None if normal is None else tuple(normal.shape)}")
        if self.robust:
            r = ((corr - src_xyz) * normal).sum(-1).detach().float() / self.log_sigma.exp()
            conf = conf / (1 + r * r) ** 2
        if self.area_range is not None:
            rng = src_xyz.detach().float().norm(dim=-1).clamp(max=self.area_range) / self.area_range
            conf = conf * rng * rng
        conf = torch.where(mask, conf, 0.0)
        if self.solver == "point_to_plane":
            R, t = point_to_plane_step(src_xyz.float(), corr.float(), normal.float(), conf)
        else:
            R, t = weighted_procrustes(src_xyz.float(), corr.float(), conf, prior=self.log_prior.exp())
        q = matrix_to_quat(R)
        out = (q, t)
        if return_logits:
            out += (logits,)
        if return_weights:
            out += (conf / conf.sum(-1, keepdim=True).clamp_min(1e-12),)
        return out
