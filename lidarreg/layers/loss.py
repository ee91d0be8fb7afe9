"""Multi-level pose loss with learnable uncertainty weights (RegFormer++ Sec. 3.8, Eqs. 18-20).

Per level ``l`` (0 = finest, as in the paper):

    L_trans^l = || t^l - t_gt ||_1                                  (Eq. 19)
    L_rot^l   = || q^l / ||q^l|| - q_gt ||_2                         (Eq. 20)
    L^l       = L_trans^l exp(-k_t) + k_t + L_rot^l exp(-k_r) + k_r  (Eq. 18)
    L         = sum_l alpha^l L^l,   alpha = (0.2, 0.4, 0.8, 1.6)  (finest first)

``k_t`` and ``k_r`` are learnable scalars shared by all levels (initialised at 0.0 and
-2.5, Sec. 4.1), which balance the units of translation and quaternion. Every level is
supervised with the same ground-truth pose.

The paper lists the weights "1.6, 0.8, 0.4, and 0.2 for four layers" without their
order; the authors' reference code (RegFormer's ``get_loss``) gives 1.6 to the coarsest
level (``1.6 * l3 + 0.8 * l2 + 0.4 * l1 + 0.2 * l0``), so that is the default here: the
initial pose, which every refinement level starts from, weighs most.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

__all__ = ["RegistrationLoss", "RegistrationLossOutput"]

#: the reference code's level weights, finest level first (the coarsest weighs 1.6)
PAPER_ALPHA = (0.2, 0.4, 0.8, 1.6)


@dataclass(frozen=True)
class RegistrationLossOutput:
    """Result of :class:`RegistrationLoss`; all terms are batch means.

    Attributes:
        total: ``()`` the loss to minimise, ``sum_l alpha^l L^l``.
        trans: ``(L,)`` ``L_trans^l`` per level, finest first.
        rot: ``(L,)`` ``L_rot^l`` per level.
        level: ``(L,)`` ``L^l`` per level (before the ``alpha`` weighting).
    """

    total: Tensor
    trans: Tensor
    rot: Tensor
    level: Tensor

    def as_dict(self) -> dict[str, float]:
        """Detached Python floats for logging: ``loss``, ``l{l}/trans``, ``l{l}/rot``, ``l{l}/loss``."""
        out = {"loss": float(self.total.detach())}
        for lvl, (t, r, s) in enumerate(zip(self.trans.tolist(), self.rot.tolist(), self.level.tolist())):
            out.update({f"l{lvl}/trans": t, f"l{lvl}/rot": r, f"l{lvl}/loss": s})
        return out


def _check_pose(x: object, name: str, width: int, batch: int | None) -> None:
    shape = f"(B, {width})" if batch is None else f"(B, {width}) = ({batch}, {width})"
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape {shape}, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating tensor of shape {shape}, got dtype {x.dtype}")
    if x.ndim != 2 or x.shape[1] != width or (batch is not None and x.shape[0] != batch):
        raise ValueError(f"{name} must have shape {shape}, got {tuple(x.shape)}")


class RegistrationLoss(nn.Module):
    """Multi-level pose loss of RegFormer++ (Sec. 3.8).

    Args:
        num_levels: number of supervised levels ``L``. Defaults to ``len(alpha)``, or 4.
        alpha: per-level weights, finest first. Default: the reference code's
            ``(0.2, 0.4, 0.8, 1.6)`` for 4 levels (the coarsest weighs 1.6); for another
            ``num_levels`` without ``alpha`` the same progression, ``1.6 / 2^(L - 1 - l)``.
        k_t_init: initial ``k_t`` (0.0, Sec. 4.1).
        k_r_init: initial ``k_r`` (-2.5, Sec. 4.1).
        sign_invariant: use ``min(||q_gt - q||, ||q_gt + q||)`` for ``L_rot`` (``q`` and
            ``-q`` are one rotation). Default False, as in the paper, where the ground
            truth is canonicalised to ``w >= 0`` and the prediction must follow.
        norm_eps: lower bound on ``||q||`` in the normalisation, so that a zero
            predicted quaternion gives a finite loss and gradient.

    Shapes (forward):
        pred: sequence of ``L`` pairs ``(q (B, 4), t (B, 3))``, finest level first;
        q_gt ``(B, 4)`` unit quaternion ``(w, x, y, z)``; t_gt ``(B, 3)``. The pose maps
        source points into the target frame (``docs/conventions.md``).
        Returns a :class:`RegistrationLossOutput` (batch-mean terms).

    Raises:
        ValueError: ``len(pred) != len(alpha)``, a pair that is not ``(q, t)``, shapes
            other than the above or batch sizes that differ; inconsistent constructor
            arguments.
        TypeError: non-tensor or non-floating inputs.
    """

    def __init__(
        self,
        num_levels: int | None = None,
        alpha: Sequence[float] | None = None,
        *,
        k_t_init: float = 0.0,
        k_r_init: float = -2.5,
        sign_invariant: bool = False,
        norm_eps: float = 1e-8,
    ) -> None:
        super().__init__()
        if alpha is None:
            levels = len(PAPER_ALPHA) if num_levels is None else num_levels
            if isinstance(levels, bool) or not isinstance(levels, int) or levels < 1:
                raise ValueError(f"num_levels must be a positive int, got {num_levels!r}")
            alpha = tuple(PAPER_ALPHA[-1] / 2 ** (levels - 1 - lvl) for lvl in range(levels))
        alpha = tuple(float(a) for a in alpha)
        if not alpha:
            raise ValueError("alpha must hold one weight per level, got an empty sequence")
        if num_levels is not None and num_levels != len(alpha):
            raise ValueError(f"num_levels = {num_levels} but alpha has {len(alpha)} weights {alpha}")
        self.alpha = alpha
        self.sign_invariant = sign_invariant
        self.norm_eps = norm_eps
        self.k_t = nn.Parameter(torch.tensor(float(k_t_init)))
        self.k_r = nn.Parameter(torch.tensor(float(k_r_init)))

    @property
    def num_levels(self) -> int:
        return len(self.alpha)

    def extra_repr(self) -> str:
        return f"alpha={self.alpha}, sign_invariant={self.sign_invariant}"

    def forward(self, pred: Sequence[tuple[Tensor, Tensor]], q_gt: Tensor, t_gt: Tensor) -> RegistrationLossOutput:
        """Loss of the predicted poses ``pred`` (finest first) against ``(q_gt, t_gt)``."""
        _check_pose(q_gt, "q_gt", 4, None)
        batch = q_gt.shape[0]
        _check_pose(t_gt, "t_gt", 3, batch)
        if isinstance(pred, Tensor) or not isinstance(pred, Sequence):
            raise TypeError(f"pred must be a sequence of (q, t) pairs, finest level first, got {type(pred).__name__}")
        if len(pred) != self.num_levels:
            raise ValueError(f"pred holds {len(pred)} levels but alpha has {self.num_levels} weights {self.alpha}")

        q_gt = torch.where(q_gt[:, :1] < 0, -q_gt, q_gt)  # canonical sign: w >= 0
        trans, rot = [], []
        for lvl, pair in enumerate(pred):
            if not isinstance(pair, Sequence) or len(pair) != 2:
                raise ValueError(f"pred[{lvl}] must be a pair (q (B, 4), t (B, 3))")
            q, t = pair
            _check_pose(q, f"pred[{lvl}][0] (q)", 4, batch)
            _check_pose(t, f"pred[{lvl}][1] (t)", 3, batch)
            q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(self.norm_eps)
            err_q = torch.linalg.vector_norm(q - q_gt, dim=-1)
            if self.sign_invariant:
                err_q = torch.minimum(err_q, torch.linalg.vector_norm(q + q_gt, dim=-1))
            trans.append((t - t_gt).abs().sum(dim=-1).mean())
            rot.append(err_q.mean())

        l_trans, l_rot = torch.stack(trans), torch.stack(rot)
        level = l_trans * torch.exp(-self.k_t) + self.k_t + l_rot * torch.exp(-self.k_r) + self.k_r
        weights = torch.tensor(self.alpha, dtype=level.dtype, device=level.device)
        return RegistrationLossOutput(total=(weights * level).sum(), trans=l_trans, rot=l_rot, level=level)
