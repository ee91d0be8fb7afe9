"""Pose regression from motion embeddings (RegFormer++ Sec. 3.7, Eq. 13-15; PWCLO-Net).

:class:`PoseHead` turns per-point motion embeddings into one rigid transformation:

* ``W = softmax_i(MLP(ME ⊕ F))`` (Eq. 13): per-point, *per-channel* attention weights
  ``w_i ∈ R^{C_me}``, the softmax taken over the valid points only (the "embedding mask"
  of PWCLO-Net);
* ``pooled = Σ_i me_i ⊙ w_i``;
* ``q = FC1(pooled) / |FC1(pooled)|`` (Eq. 14) and ``t = FC2(pooled)`` (Eq. 15).

It gives the initial pose ``(q3, t3)`` at level 3 and, in each level of
:class:`lidarreg.PWCPoseRefiner`, the residual pose ``(Δq, Δt)``.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from ..geometry import quat_normalize
from .checks import check_widths
from .helpers import make_mlp, masked_softmax

__all__ = ["PoseHead"]


class PoseHead(nn.Module):
    """Attentive pooling of motion embeddings and quaternion / translation regression.

    RegFormer++ Sec. 3.7, Eq. 13-15, after PWCLO-Net (Wang et al., CVPR 2021); Table 2:
    ``MLP [128, 64]``, ``FC1 [4]``, ``FC2 [3]``.

    Args:
        me_channels: channels ``C_me`` of the motion embedding ``ME``.
        feat_channels: channels of the per-point features ``F`` concatenated to ``ME`` for
            the attention logits (0 for none). The refiner also concatenates the
            up-sampled logits of the coarser level here (the embedding mask of PWCLO-Net).
        mlp: widths of the logit MLP; the last must equal ``me_channels`` (one weight per
            embedding channel). Hidden layers use LeakyReLU, the last is linear.
        fc_hidden: optional width of a shared ``Linear + LeakyReLU + Dropout`` between the
            pooled embedding and FC1/FC2 (the reference code uses 256 with dropout 0.5);
            None (default, as Eq. 14-15) feeds the pooled embedding to FC1/FC2 directly.
        dropout: dropout probability of that hidden layer (only with ``fc_hidden``).
        init_scale: std of the initial FC1/FC2 weights; FC1's bias starts at ``(1, 0, 0, 0)``
            and FC2's at 0, so an untrained head predicts nearly the identity.
        eps: norm below which FC1's output counts as zero (then the identity rotation).
        negative_slope: LeakyReLU slope.

    Shapes (``forward``):
        me: (B, N, C_me) or (B, h, w, C_me).
        feat: (B, N, C_f) / (B, h, w, C_f), or None when ``feat_channels == 0``.
        mask: (B, N) / (B, h, w) bool, True at valid points.
        Returns q (B, 4) unit quaternion (w, x, y, z) and t (B, 3); with
        ``return_logits=True`` also the logits (B, N, C_me) (or (B, h, w, C_me)), 0 at
        invalid points. A batch element without any valid point gets exactly the identity
        ``q = (1, 0, 0, 0)``, ``t = 0``.
    """

    def __init__(
        self,
        me_channels: int,
        feat_channels: int,
        mlp: Sequence[int] = (128, 64),
        *,
        fc_hidden: int | None = None,
        dropout: float = 0.0,
        init_scale: float = 1e-3,
        eps: float = 1e-12,
        negative_slope: float = 0.1,
    ) -> None:
        super().__init__()
        if not isinstance(me_channels, int) or isinstance(me_channels, bool) or me_channels < 1:
            raise ValueError(f"me_channels must be a positive int, got {me_channels!r}")
        if not isinstance(feat_channels, int) or isinstance(feat_channels, bool) or feat_channels < 0:
            raise ValueError(f"feat_channels must be an int >= 0, got {feat_channels!r}")
        widths = check_widths(mlp, "mlp")
        if widths[-1] != me_channels:
            raise ValueError(
                f"mlp must end with me_channels={me_channels} (one attention weight per embedding "
                f"channel, Eq. 13), got mlp={widths}"
            )
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout}")
        self.me_channels = me_channels
        self.feat_channels = feat_channels
        self.eps = float(eps)
        self.logit_mlp = make_mlp(me_channels + feat_channels, widths, last_activation=False,
                                  negative_slope=negative_slope)
        if fc_hidden is not None:
            if not isinstance(fc_hidden, int) or fc_hidden < 1:
                raise ValueError(f"fc_hidden must be None or a positive int, got {fc_hidden!r}")
            self.hidden = nn.Sequential(nn.Linear(me_channels, fc_hidden), nn.LeakyReLU(negative_slope),
                                        nn.Dropout(dropout))
            c = fc_hidden
        else:
            self.hidden = nn.Identity()
            c = me_channels
        self.fc_q = nn.Linear(c, 4)
        self.fc_t = nn.Linear(c, 3)
        with torch.no_grad():
            nn.init.normal_(self.fc_q.weight, std=init_scale)
            nn.init.normal_(self.fc_t.weight, std=init_scale)
            self.fc_q.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0]))
            self.fc_t.bias.zero_()

    def extra_repr(self) -> str:
        return f"me_channels={self.me_channels}, feat_channels={self.feat_channels}"

    def forward(
        self, me: Tensor, feat: Tensor | None, mask: Tensor, *, return_logits: bool = False
    ) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, Tensor]:
        """Pool the motion embeddings with learned attention and regress the pose (Eq. 13-15).

        Args:
            me: ``(B, N, C_me)`` or ``(B, h, w, C_me)`` motion embeddings ``ME``.
            feat: ``(B, N, C_f)`` / ``(B, h, w, C_f)`` features for the logits, or None when
                ``feat_channels == 0``.
            mask: ``(B, N)`` / ``(B, h, w)`` bool, True at valid points.
            return_logits: also return the attention logits.

        Returns:
            ``q`` ``(B, 4)`` unit quaternion (w, x, y, z) and ``t`` ``(B, 3)``; with
            ``return_logits`` also the logits ``(B, N, C_me)`` (or ``(B, h, w, C_me)``), 0 at
            invalid points. A batch element without a valid point gets the identity.
        """
        if not isinstance(me, Tensor):
            raise TypeError(f"me must be a torch.Tensor of shape (B, N, {self.me_channels}), got {type(me).__name__}")
        if me.dim() not in (3, 4) or me.shape[-1] != self.me_channels:
            raise ValueError(f"me must have shape (B, N, {self.me_channels}) or (B, h, w, {self.me_channels}), "
                             f"got {tuple(me.shape)}")
        lead = me.shape[:-1]
        if not isinstance(mask, Tensor) or mask.dtype != torch.bool:
            raise TypeError(f"mask must be a bool tensor of shape {tuple(lead)}, got "
                            f"{getattr(mask, 'dtype', type(mask).__name__)}")
        if mask.shape != lead:
            raise ValueError(f"mask must have shape {tuple(lead)} to match me, got {tuple(mask.shape)}")
        if self.feat_channels:
            if not isinstance(feat, Tensor):
                raise TypeError(f"feat must be a torch.Tensor of shape {tuple(lead) + (self.feat_channels,)}, "
                                f"got {type(feat).__name__}")
            if feat.shape != (*lead, self.feat_channels):
                raise ValueError(f"feat must have shape {tuple(lead) + (self.feat_channels,)}, got {tuple(feat.shape)}")
        elif feat is not None and feat.shape[-1] != 0:
            raise ValueError(f"feat must be None (feat_channels=0), got shape {tuple(feat.shape)}")
        B = me.shape[0]
        me = me.reshape(B, -1, self.me_channels)
        valid = mask.reshape(B, -1, 1)
        zero = torch.zeros((), dtype=me.dtype, device=me.device)
        me = torch.where(valid, me, zero)
        x = me
        if self.feat_channels:
            x = torch.cat([me, torch.where(valid, feat.reshape(B, -1, self.feat_channels), zero)], -1)
        logits = self.logit_mlp(x)  # (B, N, C_me), Eq. 13 before the softmax
        w = masked_softmax(logits, valid, dim=1)
        pooled = (me * w).sum(1)  # (B, C_me)
        h = self.hidden(pooled)
        q_raw, t = self.fc_q(h), self.fc_t(h)
        if q_raw.dtype in (torch.float16, torch.bfloat16):  # autocast: poses stay float32
            q_raw, t = q_raw.float(), t.float()
        q = quat_normalize(q_raw, self.eps)  # Eq. 14
        # t: Eq. 15
        has = valid.any(1)  # (B, 1)
        ident = torch.zeros_like(q)
        ident[:, 0] = 1
        q = torch.where(has, q, ident)
        t = torch.where(has, t, torch.zeros_like(t))
        if return_logits:
            return q, t, torch.where(valid, logits, zero).reshape(*lead, self.me_channels)
        return q, t
