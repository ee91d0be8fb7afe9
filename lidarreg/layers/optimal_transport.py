"""Feature-transformed optimal transport (RegFormer++ Sec. 3.6, Algorithm 1, Eq. 12).

The coarsest-level motion embeddings ``FE`` of the source points are strengthened with
an entropic optimal transport plan ``T`` between the source and target point features:

    C   = 1 - cos(P f_i, P g_j)                  cost, in [0, 2]      (Alg. 1, line 1)
    K   = exp(-C / eps)                                               (Alg. 1, line 2)
    v   = gamma_T / (K^T u),  u = gamma_S / (K v)   I times, u0 = 1   (Alg. 1, lines 3-7)
    T   = diag(u) K diag(v)                                           (Alg. 1, line 8)
    SF_i       = sum_j T_ij y_j / sum_j T_ij - x_i                    (Alg. 1, lines 9-10)
    FE_trans   = (T / rowsum T) ((T / colsum T)^T FE)                 (Alg. 1, lines 11-12)
    ME         = FE (+) FE_trans (+) SF                               (Eq. 12)

The Sinkhorn iterations run in the log domain (log-sum-exp updates of ``log u`` and
``log v``), so a small ``eps`` (1e-3) never overflows or underflows to NaN, in float32
too, and the unrolled iterations are differentiable with finite gradients.

Where this reads Algorithm 1 differently (see ``docs/optimal_transport.md``):

* **SF.** Alg. 1 writes ``SF = (T X) / (R_s + 1e-8) - Y`` with ``T`` of shape ``n x m``;
  ``T X`` does not typecheck (``X`` is ``n x 3``). The consistent reading, used here, is
  the flow from each source point to its soft match, ``SF_i = sum_j T_ij y_j / R_i - x_i``
  with the row sums ``R_i = sum_j T_ij``.
* **FE_trans.** ``NT x FE`` with ``NT`` of shape ``n x m`` and ``FE`` of shape ``n x D``
  only typechecks when ``n = m``. Here ``FE`` makes the round trip source -> target ->
  source: each target collects the mean embedding of the sources transported to it
  (``T`` normalised by its column sums), and each source reads back the consensus of its
  matches (``T`` normalised by its row sums). For a permutation plan this gives back
  ``FE``; for ``n = m`` and a doubly stochastic plan it is ``NT NT^T FE``.
* **Masks.** ``gamma`` is uniform over the *valid* points (``1 / n_valid``, 0 elsewhere),
  so that empty pixels carry no mass; their rows and columns of ``T`` are exactly 0.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .checks import check_mask, check_tensor

__all__ = ["FeatureOT", "log_sinkhorn"]


# --------------------------------------------------------------------------- #
# input checks
# --------------------------------------------------------------------------- #
def _check_eps_iters(eps: float | Tensor, iters: int) -> None:
    if isinstance(eps, Tensor):
        if eps.numel() != 1:
            raise ValueError(f"eps must be a positive float or a one-element tensor, got shape {tuple(eps.shape)}")
    elif isinstance(eps, bool) or not isinstance(eps, (int, float)):
        raise TypeError(f"eps must be a positive float or a one-element tensor, got {type(eps).__name__}")
    elif not (eps > 0 and math.isfinite(eps)):
        raise ValueError(f"eps must be positive and finite, got {eps!r}")
    if isinstance(iters, bool) or not isinstance(iters, int):
        raise TypeError(f"iters must be an int >= 1, got {type(iters).__name__}")
    if iters < 1:
        raise ValueError(f"iters must be >= 1, got {iters}")


# --------------------------------------------------------------------------- #
# log-domain Sinkhorn
# --------------------------------------------------------------------------- #
def _masked_logsumexp(x: Tensor, mask: Tensor, dim: int) -> Tensor:
    """``log sum_{mask} exp(x)`` over ``dim`` (removed), with zero gradient where masked.

    A reduction over no entry gives ``log(tiny)`` (finite) instead of ``-inf`` so that
    nothing downstream becomes NaN; callers discard those values.
    """
    return _logsumexp_of_masked(torch.where(mask, x, float("-inf")), dim)


def _logsumexp_of_masked(x: Tensor, dim: int) -> Tensor:
    """:func:`_masked_logsumexp` of an ``x`` that holds ``-inf`` exactly at the masked entries
    (the Sinkhorn iterations mask their kernel once instead of at every reduction)."""
    # any constant works as the shift; detached: autograd saves less
    peak = torch.nan_to_num(x.detach().amax(dim=dim, keepdim=True), nan=0.0, posinf=0.0, neginf=0.0)
    total = (x - peak).exp().sum(dim=dim, keepdim=True)
    return (total.clamp_min(torch.finfo(x.dtype).tiny).log() + peak).squeeze(dim)


def _sinkhorn(
    cost: Tensor, src_weight: Tensor, tgt_weight: Tensor, eps: float | Tensor, iters: int
) -> tuple[Tensor, Tensor]:
    """Log transport plan, finite everywhere, and the ``(B, n, m)`` mask of pairs with mass."""
    src_valid = src_weight > 0
    tgt_valid = tgt_weight > 0
    pair = src_valid[:, :, None] & tgt_valid[:, None, :]
    log_k = torch.where(pair, -cost / eps, 0.0)
    log_a = torch.where(src_valid, src_weight, torch.ones_like(src_weight)).log()
    log_b = torch.where(tgt_valid, tgt_weight, torch.ones_like(tgt_weight)).log()
    log_u = torch.zeros_like(log_a)  # u0 = 1 (Alg. 1, line 3)
    masked_k = log_k.masked_fill(~pair, float("-inf"))  # masked once for all iterations
    for _ in range(iters):
        log_v = log_b - _logsumexp_of_masked(masked_k + log_u[:, :, None], dim=1)  # v = gamma / K^T u
        log_u = log_a - _logsumexp_of_masked(masked_k + log_v[:, None, :], dim=2)  # u = gamma / K v
    return log_u[:, :, None] + log_k + log_v[:, None, :], pair


def log_sinkhorn(cost: Tensor, src_weight: Tensor, tgt_weight: Tensor, eps: float | Tensor, iters: int) -> Tensor:
    """Entropic optimal transport plan, in the log domain (RegFormer++ Alg. 1, lines 2-8).

    Runs ``iters`` Sinkhorn iterations ``v = b / (K^T u)``, ``u = a / (K v)`` from ``u = 1``
    with ``K = exp(-cost / eps)``, as log-sum-exp updates of ``log u`` and ``log v``, and
    returns ``log T = log u + log K + log v``. Since the last update is the one of ``u``,
    the row sums of ``T`` equal ``src_weight`` to rounding; the column sums converge to
    ``tgt_weight`` when both have the same total mass (balanced OT).

    Args:
        cost: ``(B, n, m)`` floating cost matrix. Entries of pairs without mass are ignored
            (they may be anything, NaN included).
        src_weight: ``(B, n)`` source marginal, same dtype as ``cost``. Entries ``<= 0``
            carry no mass: their rows of ``T`` are exactly 0.
        tgt_weight: ``(B, m)`` target marginal, same dtype as ``cost``; ``<= 0``: no mass.
        eps: entropic regularisation (``epsilon`` of Alg. 1), a positive float or a
            one-element tensor (e.g. a learnable one).
        iters: number of iterations ``I >= 1``.

    Returns:
        ``(B, n, m)`` ``log T``; ``-inf`` exactly where ``src_weight <= 0`` or
        ``tgt_weight <= 0``. Finite elsewhere, with finite gradients, for any ``eps > 0``;
        a row whose every target has no mass (or a column, likewise) is all ``-inf``.

    Raises:
        TypeError: non-tensor or non-floating input, dtypes that differ from ``cost``.
        ValueError: shapes other than ``(B, n, m)``, ``(B, n)``, ``(B, m)``; ``eps <= 0``;
            ``iters < 1``.
    """
    check_tensor(cost, "cost", "(B, n, m)", ndim=3, floating=True)
    B, n, m = cost.shape
    check_tensor(src_weight, "src_weight", f"(B, n) = ({B}, {n})", ndim=2, floating=True, dtype=cost.dtype)
    check_tensor(tgt_weight, "tgt_weight", f"(B, m) = ({B}, {m})", ndim=2, floating=True, dtype=cost.dtype)
    if tuple(src_weight.shape) != (B, n):
        raise ValueError(f"src_weight must have shape (B, n) = ({B}, {n}), got {tuple(src_weight.shape)}")
    if tuple(tgt_weight.shape) != (B, m):
        raise ValueError(f"tgt_weight must have shape (B, m) = ({B}, {m}), got {tuple(tgt_weight.shape)}")
    _check_eps_iters(eps, iters)
    log_t, pair = _sinkhorn(cost, src_weight, tgt_weight, eps, iters)
    return torch.where(pair, log_t, float("-inf"))


# --------------------------------------------------------------------------- #
# the layer
# --------------------------------------------------------------------------- #
class FeatureOT(nn.Module):
    """Feature-transformed optimal transport (RegFormer++ Sec. 3.6, Alg. 1, Eq. 12).

    ``ME = FE (+) FE_trans (+) SF`` from the coarsest-level source and target point sets
    and the motion embeddings ``FE`` of the source points (output of the Bijective
    Association Transformer, Sec. 3.5).

    * Cost: ``C_ij = 1 - cos(P f_i, P g_j)`` in ``[0, 2]``, with ``P`` the identity or,
      with ``feature_proj=True``, a learnable bias-free ``Linear`` shared by both clouds.
      A zero feature vector has cosine 0 to everything (cost 1).
    * Plan: :func:`log_sinkhorn` with balanced uniform marginals over the valid points,
      ``gamma_i = 1 / n_valid`` (sources), ``1 / m_valid`` (targets), 0 at invalid points.
    * ``SF_i = sum_j T_ij y_j / sum_j T_ij - x_i`` (the flow to the soft match of ``x_i``;
      Alg. 1's ``(T X) / R_s - Y`` read so that it typechecks).
    * ``FE_trans = (T / rowsum T) ((T / colsum T)^T FE)``: the round trip source ->
      target -> source (Alg. 1's ``NT x FE`` generalised to ``n != m``).

    Args:
        feat_channels: ``C`` of ``src_feat`` / ``tgt_feat`` (64 at level 3, Table 1).
        embed_channels: ``D`` of ``fe`` (64, Table 2).
        eps: entropic regularisation ``epsilon`` (initial value when learnable). Relative
            to the cost range ``[0, 2]``; 0.03 makes a cosine gap of 0.1 a factor ~28 in
            ``K``.
        learn_eps: learn ``eps``, parametrised as ``exp(log_eps)`` (always positive).
        iters: Sinkhorn iterations ``I`` (the paper gives none; see
            ``docs/optimal_transport.md`` for the measured convergence behind 50).
        use_sf: append ``SF`` (3 channels) to ``ME`` (Table 12 ablation).
        use_fe_trans: append ``FE_trans`` (``D`` channels) to ``ME`` (Table 12 ablation).
        feature_proj: project the features with a learnable ``Linear`` before the cost.
        proj_channels: output width of that projection (default ``feat_channels``).

    Attributes:
        out_channels: width of ``ME``: ``D + D * use_fe_trans + 3 * use_sf``. Its channels
            are ``[FE | FE_trans | SF]`` in that order, omitting the parts switched off.
        eps: the current ``epsilon`` (a float, or a 0-dim tensor when learnable).

    Shapes (forward):
        src_xyz ``(B, n, 3)``, src_feat ``(B, n, C)``, tgt_xyz ``(B, m, 3)``,
        tgt_feat ``(B, m, C)``, fe ``(B, n, D)``, all of one floating dtype;
        src_mask ``(B, n)`` and tgt_mask ``(B, m)`` ``torch.bool`` (True = valid point).
        Returns ME ``(B, n, out_channels)``, and with ``return_transport=True`` also
        ``T`` ``(B, n, m)`` (rows sum to ``1 / n_valid``).

    Invalid points: their inputs (even NaN / inf) do not affect the valid outputs, their
    rows of ``ME`` and rows / columns of ``T`` are exactly 0. A batch element with no
    valid target gives ``FE_trans = 0`` and ``SF = 0`` at its valid sources (``FE`` is
    passed through); one with no valid source gives ``ME = 0``. Outputs and gradients are
    finite for any ``eps > 0``.

    Raises:
        TypeError: a non-tensor, non-floating point input, mixed dtypes, non-bool masks.
        ValueError: a shape other than the above, naming the argument and the expected
            shape (batch sizes, ``n``, ``m``, ``C``, ``D`` must agree).
    """

    def __init__(
        self,
        feat_channels: int = 64,
        embed_channels: int = 64,
        *,
        eps: float = 0.03,
        learn_eps: bool = False,
        iters: int = 50,
        use_sf: bool = True,
        use_fe_trans: bool = True,
        feature_proj: bool = False,
        proj_channels: int | None = None,
    ) -> None:
        super().__init__()
        channels = {"feat_channels": feat_channels, "embed_channels": embed_channels}
        if proj_channels is not None:
            if not feature_proj:
                raise ValueError("proj_channels is the width of the feature projection: it needs feature_proj=True")
            channels["proj_channels"] = proj_channels
        for name, value in channels.items():
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        _check_eps_iters(eps, iters)
        self.feat_channels = feat_channels
        self.embed_channels = embed_channels
        self.iters = iters
        self.use_sf = use_sf
        self.use_fe_trans = use_fe_trans
        self.out_channels = embed_channels * (2 if use_fe_trans else 1) + (3 if use_sf else 0)
        self.proj = (
            nn.Linear(feat_channels, proj_channels or feat_channels, bias=False) if feature_proj else nn.Identity()
        )
        if learn_eps:
            self.log_eps = nn.Parameter(torch.tensor(math.log(eps)))
        else:
            self.register_parameter("log_eps", None)
            self._eps = float(eps)

    @property
    def eps(self) -> float | Tensor:
        return self._eps if self.log_eps is None else self.log_eps.exp()

    def extra_repr(self) -> str:
        if self.log_eps is None:
            eps = f"{self._eps:g}"
        else:
            eps = f"{float(self.log_eps.detach().exp()):g} (learnable)"
        return (
            f"feat_channels={self.feat_channels}, embed_channels={self.embed_channels}, eps={eps}, "
            f"iters={self.iters}, use_sf={self.use_sf}, use_fe_trans={self.use_fe_trans}, "
            f"out_channels={self.out_channels}"
        )

    def _check_inputs(
        self,
        src_xyz: Tensor,
        src_feat: Tensor,
        tgt_xyz: Tensor,
        tgt_feat: Tensor,
        fe: Tensor,
        src_mask: Tensor,
        tgt_mask: Tensor,
    ) -> None:
        check_tensor(src_xyz, "src_xyz", "(B, n, 3)", ndim=3, floating=True)
        B, n, _ = src_xyz.shape
        dtype = src_xyz.dtype
        check_tensor(tgt_xyz, "tgt_xyz", "(B, m, 3)", ndim=3, floating=True, dtype=dtype)
        m = tgt_xyz.shape[1]
        C, D = self.feat_channels, self.embed_channels
        expected = {
            "src_xyz": (src_xyz, (B, n, 3), "(B, n, 3)"),
            "tgt_xyz": (tgt_xyz, (B, m, 3), "(B, m, 3)"),
            "src_feat": (src_feat, (B, n, C), "(B, n, C)"),
            "tgt_feat": (tgt_feat, (B, m, C), "(B, m, C)"),
            "fe": (fe, (B, n, D), "(B, n, D)"),
        }
        for name, (x, shape, symbolic) in expected.items():
            check_tensor(x, name, f"{symbolic} = {shape}", ndim=3, floating=True, dtype=dtype)
            if tuple(x.shape) != shape:
                raise ValueError(
                    f"{name} must have shape {symbolic} = {shape} (B, n from src_xyz, m from tgt_xyz, "
                    f"C = feat_channels, D = embed_channels), got {tuple(x.shape)}"
                )
        check_mask(src_mask, "src_mask", (B, n), dims="(B, n)")
        check_mask(tgt_mask, "tgt_mask", (B, m), dims="(B, m)")

    def forward(
        self,
        src_xyz: Tensor,
        src_feat: Tensor,
        tgt_xyz: Tensor,
        tgt_feat: Tensor,
        fe: Tensor,
        src_mask: Tensor,
        tgt_mask: Tensor,
        *,
        return_transport: bool = False,
    ) -> Tensor | tuple[Tensor, Tensor]:
        """``ME`` ``(B, n, out_channels)``, and ``T`` ``(B, n, m)`` if ``return_transport``."""
        # under autocast the features arrive in bf16 / fp16: the log-domain Sinkhorn runs in
        # float32 (float64 if any input is) with autocast off, for its numerical range
        inputs = (src_xyz, src_feat, tgt_xyz, tgt_feat, fe)
        if all(isinstance(x, Tensor) and x.is_floating_point() for x in inputs):
            work = torch.float64 if any(x.dtype == torch.float64 for x in inputs) else torch.float32
            src_xyz, src_feat, tgt_xyz, tgt_feat, fe = (x.to(work) for x in inputs)
        with torch.autocast(device_type=src_xyz.device.type, enabled=False):
            return self._forward(src_xyz, src_feat, tgt_xyz, tgt_feat, fe, src_mask, tgt_mask, return_transport)

    def _forward(self, src_xyz, src_feat, tgt_xyz, tgt_feat, fe, src_mask, tgt_mask, return_transport):
        self._check_inputs(src_xyz, src_feat, tgt_xyz, tgt_feat, fe, src_mask, tgt_mask)
        src_m, tgt_m = src_mask[..., None], tgt_mask[..., None]
        src_xyz, src_feat, fe = (torch.where(src_m, x, 0.0) for x in (src_xyz, src_feat, fe))
        tgt_xyz, tgt_feat = (torch.where(tgt_m, x, 0.0) for x in (tgt_xyz, tgt_feat))

        f_s = F.normalize(self.proj(src_feat), dim=-1, eps=1e-6)
        f_t = F.normalize(self.proj(tgt_feat), dim=-1, eps=1e-6)
        cost = 1.0 - f_s @ f_t.transpose(1, 2)  # (B, n, m), Alg. 1 line 1

        dtype = src_xyz.dtype
        src_w = src_mask.to(dtype) / src_mask.sum(-1, keepdim=True).clamp_min(1).to(dtype)
        tgt_w = tgt_mask.to(dtype) / tgt_mask.sum(-1, keepdim=True).clamp_min(1).to(dtype)
        log_t, pair = _sinkhorn(cost, src_w, tgt_w, self.eps, self.iters)

        parts = [fe]
        if self.use_fe_trans or self.use_sf:
            by_row = _normalised(log_t, pair, dim=2)  # T / rowsum(T)
        if self.use_fe_trans:
            by_col = _normalised(log_t, pair, dim=1)  # T / colsum(T)
            parts.append(by_row @ (by_col.transpose(1, 2) @ fe))
        if self.use_sf:
            has_match = pair.any(dim=2, keepdim=True)  # False only without valid targets
            parts.append(by_row @ tgt_xyz - torch.where(has_match, src_xyz, 0.0))
        me = torch.where(src_m, torch.cat(parts, dim=-1), 0.0)
        if return_transport:
            return me, torch.where(pair, log_t, float("-inf")).exp()
        return me


def _normalised(log_t: Tensor, pair: Tensor, dim: int) -> Tensor:
    """``T / T.sum(dim)``, computed from ``log T``; exactly 0 outside ``pair``."""
    log_p = log_t - _masked_logsumexp(log_t, pair, dim).unsqueeze(dim)
    return torch.where(pair, log_p, float("-inf")).exp()
