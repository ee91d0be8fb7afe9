"""Cost volumes: the refiner's attentive cost volume, and the cost-volume associations that
replace BAT in RegFormer++ Table 11 (c) and (d).

* :class:`AttentiveCostVolume`: the attentive cost volume of PWCLO-Net (Wang et al., CVPR
  2021) between the warped source points of a level and the target level image, in each
  level of :class:`lidarreg.PWCPoseRefiner` (Sec. 3.7);

RegFormer++ (Sec. 4.8 "Ablation Study", Table 11) replaces the whole Bijective Association
Transformer (Sec. 3.5) by the cost volume "commonly used for consecutive frame association":

* (c) :class:`PWCLOCostVolume`: the attentive cost volume of PWCLO-Net on the coarsest
  level, with the neighbourhoods searched in 3D among the tokens (k = 16 targets, then 4
  sources; the public RegFormer code's "all-to-all");
* (d) :class:`FlowEmbedding3DFlow`: the all-to-all flow embedding with backward
  reliability validation of "What Matters for 3D Scene Flow Network" (Wang et al.,
  ECCV 2022, released as IRMVLab/3DFlow).

Both take the forward arguments of :class:`~lidarreg.layers.bat.BijectiveAssociation`
and return a :class:`~lidarreg.layers.bat.BATOutput`, so a network swaps them by name
through :func:`lidarreg.create_association`. Neither has cross attention: the ``src`` /
``tgt`` of their output are the input features (zeroed at invalid tokens).

Table 11 (a) is ``BijectiveAssociation(use_cross_attention=False)`` and (b) is
``BijectiveAssociation(gather=AllToAllGathering(k=16))``. See ``docs/cost_volume.md``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint as _checkpoint

from lidarreg_ops import gather_points, window_select_k

from .bat import DEFAULT_MEMORY_BUDGET, BATOutput
from .checks import check_distance, check_image, check_image_mask, check_positive_int, check_tensor, check_widths, to_pair
from .helpers import (ValidRows, flatten_image, make_mlp, masked_knn, masked_softmax, pixel_grid, thin_linear,
                      zero_invalid)
from .pyramid import PyramidLevel

__all__ = ["POSITION_CHANNELS", "AttentiveCostVolume", "CostVolumeOutput", "FlowEmbedding3DFlow", "PWCLOCostVolume", "position_encoding"]

#: channels of the position encoding ``[p_i, p_k, p_k - p_i, |p_k - p_i|]`` (PWCLO-Net)
POSITION_CHANNELS = 10


def position_encoding(center: Tensor, nbr: Tensor) -> Tensor:
    """``[p_i, p_k, p_k - p_i, |p_k - p_i|]`` of (..., k, 3) neighbours of (..., 1, 3) centres -> (..., k, 10).

    The distance has a zero (not NaN) gradient where a neighbour is its centre.
    """
    center = center.expand_as(nbr)
    diff = nbr - center
    d2 = (diff * diff).sum(-1, keepdim=True)
    pos = d2 > 0
    dist = torch.where(pos, torch.sqrt(torch.where(pos, d2, torch.ones_like(d2))), torch.zeros_like(d2))
    return torch.cat([center, nbr, diff, dist], -1)


def _safe_norm(diff: Tensor) -> Tensor:
    """``|diff|`` over the last dim, keepdim, with a zero (not NaN) gradient at 0."""
    d2 = (diff * diff).sum(-1, keepdim=True)
    pos = d2 > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, d2, torch.ones_like(d2))), torch.zeros_like(d2))


# --------------------------------------------------------------------------- #
# the refiner's cost volume
# --------------------------------------------------------------------------- #
class CostVolumeOutput(NamedTuple):
    """What :class:`AttentiveCostVolume` returns with ``matches=True``.

    Attributes:
        cost: (B, h, w, C) the cost volume, zero at invalid source pixels.
        corr: (B, h, w, 3) the correspondence of every source point in the target frame,
            zero where ``has_match`` is False.
        has_match: (B, h, w) bool: valid source pixels with at least 3 target neighbours.
        mass: (B, h, w) the planarity of each match's neighbourhood in [0, 1] (0 without a match).
        normal: (B, h, w, 3) the unit normal of each match's plane (0 without a match), or None.
    """

    cost: Tensor
    corr: Tensor
    has_match: Tensor
    mass: Tensor
    normal: Tensor | None = None


class AttentiveCostVolume(nn.Module):
    """Attentive cost volume between warped source points and a target level image.

    After PWCLO-Net / HALFlow (Wang et al. 2021), on range images (RegFormer++ Sec. 3.7,
    Table 2: ``K = 4, 6``, MLPs ``[128, 64, 64], [128, 64]``).

    (a) **point-to-patch**: for each warped source point ``p_i`` (feature ``f_i``), the
    ``k_target`` nearest valid target points ``q_k`` (features ``g_k``) in a
    ``kernel_target`` window of the target image around ``p_i``'s re-projected pixel
    (no distance limit). With the position encoding
    ``e_ik = [p_i, q_k, q_k - p_i, |q_k - p_i|]``::

        h_ik  = MLP1(e_ik ⊕ f_i ⊕ g_k)
        a_ik  = softmax_k(MLP2_a(E_a(e_ik) ⊕ h_ik))        (per channel)
        c_i   = Σ_k a_ik ⊙ h_ik

    (b) **patch-to-patch**: the ``k_source`` nearest valid source points ``p_j`` within
    ``max_dist_source`` in a ``kernel_source`` window of the source image around the
    point's own pixel (the point itself included)::

        b_ij  = softmax_j(MLP2_b(E_b(e_ij) ⊕ f_i ⊕ c_j))    (per channel)
        cv_i  = Σ_j b_ij ⊙ c_j

    ``E_a``, ``E_b`` are ``Linear + LeakyReLU`` to ``mlp1[-1]`` channels. MLP1 and the
    encodings end with LeakyReLU; the attention MLPs end linear (logits). The softmaxes run
    over valid neighbours only; a point without any target neighbour gets ``c_i = 0``.

    Args:
        in_channels: feature channels of the source (and target) level.
        kernel_target: odd (h, w) window in the target image (5 x 15, 7 x 25, 11 x 41 at
            levels 2 / 1 / 0).
        k_target: neighbours in the target (Table 2: 6; 10 at level 0).
        kernel_source: odd window in the source image (3 x 5).
        k_source: neighbours in the source (4).
        max_dist_source: distance bound in the source, metres (4.5 / 2.0 / 1.0 m at levels
            2 / 1 / 0); None for no bound.
        mlp1: widths of MLP1; the output has ``mlp1[-1]`` channels.
        mlp2: widths of the attention MLPs; must end with ``mlp1[-1]``.
        target_channels: feature channels of the target if they differ (default
            ``in_channels``).
        matches: also return a correspondence of every source point (for
            correspondence-based pose residuals, :class:`lidarreg.ProcrustesPoseHead`). A soft
            match among the target neighbours, ``c_i = Σ_k s_ik q_k`` with one scalar logit per
            neighbour, ``s_ik = softmax_k(w · h_ik + b - beta |q_k - p_i|^2)`` (a learned
            ``beta = exp(log_beta)``, initially ``match_beta`` per m^2; ``w``, ``b`` start at
            0). With ``n_i`` the normal of the neighbours' covariance (smallest eigenvector, no
            gradient), the match is
            ``y_i = p_i + n_i n_i^T (c_i - p_i) + g (I - n_i n_i^T)(c_i - p_i)``, with a learned
            in-plane gain ``g`` in [0, 1] (initially ``match_tangent``): 1 is the soft match
            itself (point-to-point), near 0 the foot of the point on the target surface
            (point-to-plane: in-plane offsets between samples of two sensor grids, which never
            coincide, pull no more). A point with fewer than 3 neighbours has no match; the
            mass of the others is ``g + (1 - g) * planarity``, with the planarity
            ``(l2 - l1) / l3`` of the covariance (eigenvalues ascending): a plane match weighs
            edges and clutter less.
        match_beta: the initial ``beta`` (per m^2).
        match_radius: target neighbours farther than this (metres) from ``p_i`` take no part in
            its match (None: all ``k_target``).
        match_tangent: the initial in-plane gain ``g``, in (0, 1].
        match_normals: always fit the planes (in inference with ``g = 1`` too, where the
            matches do not need them), for a head that reads the normals.

            The plane of a match can also come from outside: ``forward(..., target_planes=
            (normal, planarity))`` gives every target pixel a plane (e.g.
            :func:`lidarreg.layers.surfels.block_planes`, fitted to the dense image the level
            was sampled from); a match then takes the soft-match average of its neighbours'
            normals (signs aligned with the nearest's) and planarities, and needs one
            neighbour instead of 3.
        wrap: wrap windows around the azimuth seam (360-degree scans).
        backend: backend of :func:`lidarreg_ops.window_select_k`.

    Shapes (``forward(source, target, warped_xyz, pixels)``):
        source: :class:`PyramidLevel` (B, h, w) with C = ``in_channels``.
        target: :class:`PyramidLevel` (B, H, W).
        warped_xyz: (B, h, w, 3) source points in the target frame.
        pixels: (B, h, w, 2) int64 (row, col) of the warped points in the target image,
            (-1, -1) for points that cannot be re-projected (they find nothing).
        target_planes: optional ``(normal (B, H, W, 3), planarity (B, H, W))`` of the target
            pixels (``matches=True`` only).
        Returns (B, h, w, ``mlp1[-1]``), zero at invalid source pixels. With
        ``matches=True``: :class:`CostVolumeOutput` ``(cost, corr (B, h, w, 3) the
        correspondences y_i in the target frame, has_match (B, h, w) bool, mass (B, h, w)
        the planarity of each match, normal (B, h, w, 3))``; ``corr``, ``mass`` and
        ``normal`` are 0 where ``has_match`` is False (invalid sources, or fewer than 3
        target neighbours; 1 with ``target_planes``).
    """

    def __init__(
        self,
        in_channels: int,
        kernel_target: int | Sequence[int] = (5, 15),
        k_target: int = 6,
        kernel_source: int | Sequence[int] = (3, 5),
        k_source: int = 4,
        max_dist_source: float | None = 4.5,
        mlp1: Sequence[int] = (128, 64, 64),
        mlp2: Sequence[int] = (128, 64),
        *,
        target_channels: int | None = None,
        matches: bool = False,
        match_beta: float = 2.0,
        match_tangent: float = 1.0,
        match_radius: float | None = None,
        match_normals: bool = False,
        wrap: bool = True,
        backend: str | None = None,
        negative_slope: float = 0.1,
    ) -> None:
        super().__init__()
        if not isinstance(in_channels, int) or isinstance(in_channels, bool) or in_channels < 0:
            raise ValueError(f"in_channels must be an int >= 0, got {in_channels!r}")
        if not (isinstance(match_beta, (int, float)) and not isinstance(match_beta, bool) and match_beta > 0):
            raise ValueError(f"match_beta must be a positive number (per m^2), got {match_beta!r}")
        if not (isinstance(match_tangent, (int, float)) and not isinstance(match_tangent, bool)
                and 0 < match_tangent <= 1):
            raise ValueError(f"match_tangent must be a number in (0, 1], got {match_tangent!r}")
        tc = in_channels if target_channels is None else target_channels
        if not isinstance(tc, int) or isinstance(tc, bool) or tc < 0:
            raise ValueError(f"target_channels must be an int >= 0 or None, got {target_channels!r}")
        self.in_channels, self.target_channels = in_channels, tc
        self.kernel_target = to_pair(kernel_target, "kernel_target", odd=True)
        self.kernel_source = to_pair(kernel_source, "kernel_source", odd=True)
        self.k_target = check_positive_int(k_target, "k_target")
        self.k_source = check_positive_int(k_source, "k_source")
        self.max_dist_source = check_distance(max_dist_source, "max_dist_source")
        m1 = check_widths(mlp1, "mlp1")
        m2 = check_widths(mlp2, "mlp2")
        if m2[-1] != m1[-1]:
            raise ValueError(f"mlp2 must end with mlp1[-1]={m1[-1]} (per-channel attention weights), got mlp2={m2}")
        self.out_channels = c = m1[-1]
        self.wrap = bool(wrap)
        self.backend = backend
        act = dict(negative_slope=negative_slope)
        self.mlp1 = make_mlp(POSITION_CHANNELS + in_channels + tc, m1, **act)
        self.enc_a = make_mlp(POSITION_CHANNELS, (c,), **act)
        self.attn_a = make_mlp(2 * c, m2, last_activation=False, **act)
        self.enc_b = make_mlp(POSITION_CHANNELS, (c,), **act)
        self.attn_b = make_mlp(c + in_channels + c, m2, last_activation=False, **act)
        self.matches = bool(matches)
        if self.matches:
            self.match_logit = nn.Linear(c, 1)
            self.log_beta = nn.Parameter(torch.tensor(math.log(float(match_beta))))
            self.match_radius = check_distance(match_radius, "match_radius")
            self.tangent = nn.Parameter(torch.tensor(float(match_tangent)))
            self.match_normals = bool(match_normals)
            with torch.no_grad():  # an untrained match: the distance-weighted nearest points
                self.match_logit.weight.zero_()
                self.match_logit.bias.zero_()

    def extra_repr(self) -> str:
        return (f"in_channels={self.in_channels}, kernel_target={self.kernel_target}, k_target={self.k_target}, "
                f"kernel_source={self.kernel_source}, k_source={self.k_source}, "
                f"max_dist_source={self.max_dist_source}, matches={self.matches}")

    def _check(self, source: PyramidLevel, target: PyramidLevel, warped_xyz: Tensor, pixels: Tensor) -> None:
        if not isinstance(source, PyramidLevel):
            raise TypeError(f"source must be a PyramidLevel, got {type(source).__name__}")
        if not isinstance(target, PyramidLevel):
            raise TypeError(f"target must be a PyramidLevel, got {type(target).__name__}")
        B, h, w, _ = source.xyz.shape
        if source.channels != self.in_channels:
            raise ValueError(f"source.feat must have {self.in_channels} channels, got {source.channels}")
        if target.channels != self.target_channels:
            raise ValueError(f"target.feat must have {self.target_channels} channels, got {target.channels}")
        if target.xyz.shape[0] != B:
            raise ValueError(f"batch size mismatch: source has B={B}, target has B={target.xyz.shape[0]}")
        if target.xyz.dtype != source.xyz.dtype:
            raise TypeError(f"target.xyz must have the dtype of source.xyz ({source.xyz.dtype}), "
                            f"got {target.xyz.dtype}")
        check_tensor(warped_xyz, "warped_xyz", f"({B}, {h}, {w}, 3)", ndim=4, last=3)
        if warped_xyz.shape[:3] != (B, h, w) or warped_xyz.dtype != source.xyz.dtype:
            raise ValueError(f"warped_xyz must have shape ({B}, {h}, {w}, 3) and dtype {source.xyz.dtype}, "
                             f"got {tuple(warped_xyz.shape)} {warped_xyz.dtype}")
        check_tensor(pixels, "pixels", f"({B}, {h}, {w}, 2)", ndim=4, last=2)
        if pixels.dtype != torch.int64 or pixels.shape[:3] != (B, h, w):
            raise ValueError(f"pixels must be int64 of shape ({B}, {h}, {w}, 2), "
                             f"got {tuple(pixels.shape)} {pixels.dtype}")

    def target_neighbours(self, source: PyramidLevel, target: PyramidLevel, warped_xyz: Tensor,
                          pixels: Tensor) -> tuple[Tensor, Tensor]:
        """The point-to-patch lookup (a) alone.

        Returns:
            idx: (B, h, w, k_target) flat indices ``row * W + col`` into the target image,
            -1 padded, nearest first (-1 everywhere at invalid source pixels and at pixels
            (-1, -1)); dist2: (B, h, w, k_target) squared distances (not differentiable).
        """
        self._check(source, target, warped_xyz, pixels)
        return self._target_neighbours(source.mask, target, warped_xyz, pixels)

    def _target_neighbours(self, src_mask: Tensor, target: PyramidLevel, warped_xyz: Tensor,
                           pixels: Tensor) -> tuple[Tensor, Tensor]:
        ok = src_mask & (pixels >= 0).all(-1)
        query = torch.where(ok[..., None], warped_xyz.detach(), torch.full_like(warped_xyz, float("nan")))
        ref = zero_invalid(target.xyz.detach(), target.mask)
        return window_select_k(ref, pixels.clamp(min=0), query, kernel=self.kernel_target, k=self.k_target,
                               max_dist=None, wrap=self.wrap, backend=self.backend)

    def forward(self, source: PyramidLevel, target: PyramidLevel, warped_xyz: Tensor, pixels: Tensor,
                target_planes: tuple[Tensor, Tensor] | None = None) -> Tensor:
        self._check(source, target, warped_xyz, pixels)
        if target_planes is not None:
            if not self.matches:
                raise ValueError("target_planes needs matches=True")
            normal, planarity = target_planes
            check_tensor(normal, "target_planes[0] (normal)", f"{tuple(target.xyz.shape)}", ndim=4, last=3)
            if normal.shape != target.xyz.shape or planarity.shape != target.mask.shape:
                raise ValueError(f"target_planes must be (normal {tuple(target.xyz.shape)}, planarity "
                                 f"{tuple(target.mask.shape)}), got {tuple(normal.shape)}, {tuple(planarity.shape)}")
        valid = source.mask
        B, h, w, _ = source.xyz.shape
        n_target = target.xyz.shape[1] * target.xyz.shape[2]
        fs = zero_invalid(source.feat, valid)
        pw = zero_invalid(warped_xyz, valid)
        xt = zero_invalid(target.xyz, target.mask)
        ft = zero_invalid(target.feat, target.mask)
        # the per-neighbour MLPs run on the rows of the valid source pixels only (the output is
        # zero at the others)
        rows = ValidRows(valid)
        pw_v, fs_v = rows.take(pw), rows.take(fs)  # (n, 3), (n, C)

        # (a) point-to-patch: warped source point -> window of the target image
        idx_t, _ = self._target_neighbours(valid, target, warped_xyz, pixels)  # (B, h, w, kt)
        idx_t = rows.neighbours(idx_t, n_target)  # (n, kt)
        qk = rows.gather(xt, idx_t)  # (n, kt, 3)
        gk = rows.gather(ft, idx_t)  # (n, kt, Ct)
        e = position_encoding(pw_v.unsqueeze(-2), qk)
        fi = fs_v.unsqueeze(-2).expand(*idx_t.shape, fs_v.shape[-1])
        hk = self.mlp1(torch.cat([e, fi, gk], -1))  # (n, kt, C)
        a = masked_softmax(self.attn_a(torch.cat([self.enc_a(e), hk], -1)), (idx_t >= 0).unsqueeze(-1), dim=-2)
        cost = rows.scatter((a * hk).sum(-2))  # (B, h, w, C)
        if self.matches:
            planes = None
            if target_planes is not None:  # the planes of the neighbours, (n, kt, 3) and (n, kt)
                planes = (rows.gather(zero_invalid(target_planes[0], target.mask), idx_t),
                          rows.gather(zero_invalid(target_planes[1].unsqueeze(-1), target.mask), idx_t).squeeze(-1))
            corr, has_match, mass, normal = self._matches(pw_v, qk, hk, e[..., 9] ** 2, idx_t >= 0, rows, planes)

        # (b) patch-to-patch: aggregate the costs of the source neighbours
        xs = zero_invalid(source.xyz, valid)
        query = torch.where(valid[..., None], xs.detach(), torch.full_like(xs, float("nan")))
        idx_s, _ = window_select_k(xs.detach(), pixel_grid(B, h, w, xs.device), query, kernel=self.kernel_source,
                                   k=self.k_source, max_dist=self.max_dist_source, wrap=self.wrap,
                                   backend=self.backend)  # (B, h, w, ks)
        idx_s = rows.neighbours(idx_s, h * w)  # (n, ks)
        pj = rows.gather(pw, idx_s)  # warped neighbours: same distances as in the source
        cj = rows.gather(cost, idx_s)  # (n, ks, C)
        e = position_encoding(pw_v.unsqueeze(-2), pj)
        fi = fs_v.unsqueeze(-2).expand(*idx_s.shape, fs_v.shape[-1])
        b = masked_softmax(self.attn_b(torch.cat([self.enc_b(e), fi, cj], -1)), (idx_s >= 0).unsqueeze(-1), dim=-2)
        out = rows.scatter((b * cj).sum(-2))
        if self.matches:
            return CostVolumeOutput(out, corr, has_match, mass, normal)
        return out

    def _matches(self, p: Tensor, qk: Tensor, hk: Tensor, d2: Tensor, nb: Tensor, rows: ValidRows,
                 planes: tuple[Tensor, Tensor] | None = None):
        """The correspondences of the valid source rows: p (n, 3), their neighbours qk (n, k, 3),
        features hk (n, k, C), squared distances d2 (n, k), validity nb (n, k), optionally the
        neighbours' planes (normals (n, k, 3), planarities (n, k)) -> corr (B, h, w, 3),
        has_match (B, h, w), mass (B, h, w), normal (B, h, w, 3) (see ``matches`` in the class
        docstring)."""
        if self.match_radius is not None:
            nb = nb & (d2.detach() <= self.match_radius ** 2)
        s = masked_softmax(self.match_logit(hk).squeeze(-1) - self.log_beta.exp() * d2, nb, dim=-1)
        c = (s.unsqueeze(-1) * qk).sum(-2)  # the soft match (n, 3)
        g = self.tangent.clamp(0.0, 1.0)
        if planes is not None:  # the neighbours' own planes, soft-averaged
            ok = nb.any(-1)
            with torch.no_grad():
                nk = planes[0]
                flip = (nk * nk[:, :1]).sum(-1, keepdim=True) < 0
                normal = F.normalize((s.detach().unsqueeze(-1) * torch.where(flip, -nk, nk)).sum(-2), dim=-1)
                planarity = (s.detach() * planes[1]).sum(-1)
        else:
            ok = nb.sum(-1) >= 3
            if (not self.match_normals and not torch.is_grad_enabled() and not torch.compiler.is_compiling()
                    and bool(g >= 1)):
                # point matches in inference: the plane changes nothing (the same values, no eigh)
                y = torch.where(ok.unsqueeze(-1), c, torch.zeros_like(c))
                mass = ok.to(c.dtype)
                has_match = rows.scatter(mass.unsqueeze(-1)).squeeze(-1) > 0
                return rows.scatter(y), has_match, rows.scatter(mass.unsqueeze(-1)).squeeze(-1), None
            with torch.no_grad():  # the plane of the neighbours: normal and planarity
                w = nb.to(torch.float64)
                cnt = w.sum(-1, keepdim=True)
                q64 = qk.detach().double()
                mean = (w.unsqueeze(-1) * q64).sum(-2) / cnt.clamp_min(1)
                dq = (q64 - mean.unsqueeze(-2)) * w.unsqueeze(-1)
                cov = dq.transpose(-1, -2) @ dq / cnt.clamp_min(1).unsqueeze(-1)
                evals, evecs = torch.linalg.eigh(cov)
                normal = evecs[..., 0].to(c.dtype)  # (n, 3)
                planarity = ((evals[..., 1] - evals[..., 0]) / evals[..., 2].clamp_min(1e-12)).clamp(0, 1)
                planarity = torch.where(evals[..., 2] > 0, planarity, torch.zeros_like(planarity)).to(c.dtype)
        mass = torch.where(ok, g + (1 - g) * planarity, torch.zeros_like(planarity))
        off = c - p
        along = (off * normal).sum(-1, keepdim=True) * normal
        y = p + along + g * (off - along)
        y = torch.where(ok.unsqueeze(-1), y, torch.zeros_like(y))
        normal = torch.where(ok.unsqueeze(-1), normal, torch.zeros_like(normal))
        has_match = rows.scatter(ok.unsqueeze(-1).to(c.dtype)).squeeze(-1) > 0
        return (rows.scatter(y), has_match, rows.scatter(mass.unsqueeze(-1)).squeeze(-1),
                rows.scatter(normal))


# --------------------------------------------------------------------------- #
# shared part: inputs, patch-to-patch aggregation, output
# --------------------------------------------------------------------------- #
class _CostVolumeAssociation(nn.Module):
    """Input checks, the patch-to-patch stage and the :class:`BATOutput` of both modules.

    Subclasses implement :meth:`point_to_patch` (the per-source cost ``c_i``).
    """

    def __init__(
        self,
        dim: int,
        k_source: int,
        max_dist_source: float | None,
        mlp1: Sequence[int],
        mlp2: Sequence[int],
        negative_slope: float,
        knn_backend: str | None,
    ) -> None:
        super().__init__()
        if not isinstance(dim, int) or isinstance(dim, bool) or dim < 1:
            raise ValueError(f"dim must be a positive int (feature channels C), got {dim!r}")
        m1, m2 = check_widths(mlp1, "mlp1"), check_widths(mlp2, "mlp2")
        if m2[-1] != m1[-1]:
            raise ValueError(f"mlp2 must end with mlp1[-1]={m1[-1]} (per-channel attention weights), got mlp2={m2}")
        self.dim = dim
        self.out_dim = c = m1[-1]
        self.widths, self.attn_widths = m1, m2
        self.k_source = check_positive_int(k_source, "k_source")
        self.max_dist_source = check_distance(max_dist_source, "max_dist_source")
        self.negative_slope = float(negative_slope)
        self.knn_backend = knn_backend
        act = dict(negative_slope=negative_slope)
        # patch-to-patch (PWCLO-Net / HALFlow): b_ij = softmax_j(MLP2_b(E_b(e_ij) ⊕ f_i ⊕ c_j))
        self.enc_b = make_mlp(POSITION_CHANNELS, (c,), **act)
        self.attn_b = make_mlp(c + dim + c, m2, last_activation=False, **act)

    # ------------------------------------------------------------------ inputs
    def _inputs(self, src_feat, src_xyz, src_mask, tgt_feat, tgt_xyz, tgt_mask):
        check_image(src_feat, "src_feat", self.dim)
        check_image(tgt_feat, "tgt_feat", self.dim)
        if tgt_feat.shape[0] != src_feat.shape[0]:
            raise ValueError(f"tgt_feat must have the batch size of src_feat (B={src_feat.shape[0]}), "
                             f"got shape {tuple(tgt_feat.shape)}")
        if tgt_feat.dtype != src_feat.dtype:
            raise TypeError(f"tgt_feat must have the dtype of src_feat ({src_feat.dtype}), got {tgt_feat.dtype}")
        for name, p, f in (("src_xyz", src_xyz, src_feat), ("tgt_xyz", tgt_xyz, tgt_feat)):
            check_image(p, name, 3)
            if p.shape[:3] != f.shape[:3]:
                raise ValueError(f"{name} must have shape (B, h, w, 3) = {(*f.shape[:3], 3)}, got {tuple(p.shape)}")
        src_mask = check_image_mask(src_mask, "src_mask", src_feat)
        tgt_mask = check_image_mask(tgt_mask, "tgt_mask", tgt_feat)
        dtype = src_feat.dtype
        src = zero_invalid(src_feat, src_mask)
        tgt = zero_invalid(tgt_feat, tgt_mask)
        sxyz = zero_invalid(src_xyz.to(dtype), src_mask)
        txyz = zero_invalid(tgt_xyz.to(dtype), tgt_mask)
        return src, sxyz, src_mask, tgt, txyz, tgt_mask

    # ------------------------------------------------------------------ stages
    def point_to_patch(self, xs: Tensor, fs: Tensor, sm: Tensor, xt: Tensor, ft: Tensor, tm: Tensor) -> Tensor:
        """Per-source cost ``c_i``: ``(B, n, out_dim)``, zero at invalid sources."""
        raise NotImplementedError

    def source_neighbours(self, xs: Tensor, sm: Tensor) -> Tensor:
        """``(B, n, k_source)`` indices of each valid source's nearest valid sources (itself
        first), within ``max_dist_source``; -1 padded (all -1 at invalid sources)."""
        k = max(1, min(self.k_source, xs.shape[1]))
        idx = masked_knn(xs, sm, xs, sm, k, backend=self.knn_backend)
        if self.max_dist_source is not None:
            d2 = ((gather_points(xs.detach(), idx) - xs.detach().unsqueeze(2)) ** 2).sum(-1)
            idx = torch.where(d2 <= self.max_dist_source**2, idx, torch.full_like(idx, -1))
        return idx

    def patch_to_patch(self, xs: Tensor, fs: Tensor, sm: Tensor, cost: Tensor) -> Tensor:
        """``fe_i = Σ_j b_ij ⊙ c_j`` over the source neighbours: ``(B, n, out_dim)``."""
        idx = self.source_neighbours(xs, sm)  # (B, n, ks)
        pj = gather_points(xs, idx)  # (B, n, ks, 3)
        cj = gather_points(cost, idx)  # (B, n, ks, out)
        e = position_encoding(xs.unsqueeze(-2), pj)  # (B, n, ks, 10)
        fi = fs.unsqueeze(-2).expand(*idx.shape, fs.shape[-1])
        b = masked_softmax(self.attn_b(torch.cat([self.enc_b(e), fi, cj], -1)), (idx >= 0).unsqueeze(-1), dim=-2)
        return zero_invalid((b * cj).sum(-2), sm)

    def forward(
        self,
        src_feat: Tensor,
        src_xyz: Tensor,
        src_mask: Tensor | None,
        tgt_feat: Tensor,
        tgt_xyz: Tensor,
        tgt_mask: Tensor | None,
    ) -> BATOutput:
        src, sxyz, src_mask, tgt, txyz, tgt_mask = self._inputs(src_feat, src_xyz, src_mask, tgt_feat, tgt_xyz,
                                                               tgt_mask)
        xs, fs, sm = flatten_image(sxyz, src, src_mask)
        xt, ft, tm = flatten_image(txyz, tgt, tgt_mask)
        cost = self.point_to_patch(xs, fs, sm, xt, ft, tm)
        fe = self.patch_to_patch(xs, fs, sm, cost)
        return BATOutput(fe=fe, src=src, tgt=tgt, src_mask=src_mask, tgt_mask=tgt_mask, src_xyz=sxyz, tgt_xyz=txyz)


# --------------------------------------------------------------------------- #
# Table 11 (c): PWCLO-Net's attentive cost volume
# --------------------------------------------------------------------------- #
class PWCLOCostVolume(_CostVolumeAssociation):
    """PWCLO-Net's attentive cost volume as the coarse association (RegFormer++ Table 11 (c)).

    The equations of :class:`AttentiveCostVolume` (PWCLO-Net /
    HALFlow), on the token *point sets* of the coarsest level instead of range-image
    windows: there is no pose yet to warp with, and the reference RegFormer code searched
    these neighbourhoods globally in 3D. With ``x_i, f_i`` the source tokens, ``y_k, g_k``
    the target tokens and ``e_ik = [x_i, y_k, y_k - x_i, |y_k - x_i|]``:

    (a) **point-to-patch**, over the ``k_target`` nearest valid targets of ``x_i`` in 3D
    (:func:`lidarreg_ops.knn_points`)::

        h_ik = MLP1(e_ik ⊕ f_i ⊕ g_k)
        a_ik = softmax_k(MLP2_a(E_a(e_ik) ⊕ h_ik))        (per channel)
        c_i  = Σ_k a_ik ⊙ h_ik

    (b) **patch-to-patch**, over the ``k_source`` nearest valid sources ``x_j`` of ``x_i``
    (itself included; within ``max_dist_source`` if given)::

        b_ij = softmax_j(MLP2_b(E_b(e_ij) ⊕ f_i ⊕ c_j))    (per channel)
        fe_i = Σ_j b_ij ⊙ c_j

    ``E_a``, ``E_b``: Linear + LeakyReLU to ``mlp1[-1]``; MLP1 ends with LeakyReLU, the
    attention MLPs end linear. The layers have the names (and shapes) of
    ``AttentiveCostVolume``'s. No cross attention: ``src`` / ``tgt`` of the output are the
    input features. Softmaxes run over valid neighbours only; a source without a valid
    target gets ``c_i = 0``; invalid sources get ``fe = 0``.

    Args:
        dim: feature channels ``C`` (64).
        k_target: target neighbours (16, the reference code's global top-16).
        k_source: source neighbours (4).
        max_dist_source: bound on the source neighbours, metres; ``None`` (default) for none.
        mlp1, mlp2: cost-volume MLPs (Table 2: ``[128, 64, 64]``, ``[128, 64]``);
            ``mlp2[-1] == mlp1[-1]`` is the output width.
        negative_slope: of the LeakyReLUs (PWCLO-Net: 0.1).
        knn_backend: :func:`lidarreg_ops.knn_points` backend (``None`` = best available).

    Forward:
        ``src_feat`` ``(B, h, w, C)``, ``src_xyz`` ``(B, h, w, 3)``, ``src_mask``
        ``(B, h, w)`` bool | None, ``tgt_feat`` ``(B, h', w', C)``, ``tgt_xyz``,
        ``tgt_mask`` -> :class:`~lidarreg.layers.bat.BATOutput` with ``fe``
        ``(B, h * w, mlp1[-1])``.
    """

    def __init__(
        self,
        dim: int = 64,
        k_target: int = 16,
        k_source: int = 4,
        max_dist_source: float | None = None,
        mlp1: Sequence[int] = (128, 64, 64),
        mlp2: Sequence[int] = (128, 64),
        negative_slope: float = 0.1,
        knn_backend: str | None = None,
    ) -> None:
        super().__init__(dim, k_source, max_dist_source, mlp1, mlp2, negative_slope, knn_backend)
        self.k_target = check_positive_int(k_target, "k_target")
        c, act = self.out_dim, dict(negative_slope=negative_slope)
        self.mlp1 = make_mlp(POSITION_CHANNELS + 2 * dim, self.widths, **act)
        self.enc_a = make_mlp(POSITION_CHANNELS, (c,), **act)
        self.attn_a = make_mlp(2 * c, self.attn_widths, last_activation=False, **act)

    def extra_repr(self) -> str:
        return (f"dim={self.dim}, k_target={self.k_target}, k_source={self.k_source}, "
                f"max_dist_source={self.max_dist_source}, mlp1={self.widths}, mlp2={self.attn_widths}")

    def target_neighbours(self, xs: Tensor, sm: Tensor, xt: Tensor, tm: Tensor) -> Tensor:
        """``(B, n, k)`` indices of the nearest valid targets of each valid source (-1 padded)."""
        k = max(1, min(self.k_target, xt.shape[1]))
        return masked_knn(xs, sm, xt, tm, k, backend=self.knn_backend)

    def point_to_patch(self, xs: Tensor, fs: Tensor, sm: Tensor, xt: Tensor, ft: Tensor, tm: Tensor) -> Tensor:
        idx = self.target_neighbours(xs, sm, xt, tm)  # (B, n, kt)
        yk = gather_points(xt, idx)  # (B, n, kt, 3)
        gk = gather_points(ft, idx)  # (B, n, kt, C)
        e = position_encoding(xs.unsqueeze(-2), yk)
        fi = fs.unsqueeze(-2).expand(*idx.shape, fs.shape[-1])
        h = self.mlp1(torch.cat([e, fi, gk], -1))  # (B, n, kt, out)
        a = masked_softmax(self.attn_a(torch.cat([self.enc_a(e), h], -1)), (idx >= 0).unsqueeze(-1), dim=-2)
        return zero_invalid((a * h).sum(-2), sm)


# --------------------------------------------------------------------------- #
# Table 11 (d): all-to-all flow embedding with backward reliability validation
# --------------------------------------------------------------------------- #
class FlowEmbedding3DFlow(_CostVolumeAssociation):
    """All-to-all flow embedding with backward reliability validation (RegFormer++ Table 11 (d)).

    The initial flow embedding of "What Matters for 3D Scene Flow Network" (Wang et al.,
    ECCV 2022), as released in IRMVLab/3DFlow (``All2AllCostVolume``), on the token point
    sets. With ``f~ = (f - mean_c f) / std_c f`` the per-token standardised features
    (their channel-wise product is the per-channel term of the Pearson / "cosine"
    similarity the paper chose), ``e_ij = [x_i, y_j, y_j - x_i, |y_j - x_i|]``:

    1. **backward reliability** of each valid target ``y_j``, from the backward direction
       (target -> every valid source), per channel::

           r_j = max_i (f~_i ⊙ g~_j)          R_j = E_r(r_j)

       (``E_r``: Linear + LeakyReLU, ``C -> C``). A target with no similar source (occluded,
       new, moving) has low ``r_j``. Computed exactly in ``O((n + m) C)``:
       ``max_i (a b_i) = max(a max_i b_i, a min_i b_i)``.
    2. **all-to-all forward embedding** over *every* valid target, validated by ``R_j``::

           h_ij = MLP1(e_ij ⊕ f~_i ⊕ g~_j ⊕ R_j)
           a_ij = softmax_j(MLP2_a(E_a(e_ij) ⊕ h_ij))     (per channel, all valid j)
           c_i  = Σ_j a_ij ⊙ h_ij

    3. **patch-to-patch** over the ``k_source`` nearest valid sources (as PWCLO-Net, with
       the raw features ``f_i``)::

           b_ij = softmax_j(MLP2_b(E_b(e_ij) ⊕ f_i ⊕ c_j))
           fe_i = Σ_j b_ij ⊙ c_j

    The reliability thus weights the forward pairs through MLP1 and the attention
    softmax (learned), as in the released code; it is not a fixed multiplicative gate.
    Differences from that code (see ``docs/cost_volume.md``): ``r_j`` is taken per target
    over valid sources (the code takes the max over the first axis of the kNN-grouped
    tensor, which is per target only when every source lists the targets in one order);
    the standardisation uses the biased variance plus ``eps`` (the code divides by
    ``torch.std`` without ``eps``); LeakyReLU and no BatchNorm everywhere (the code's
    ``E_r`` is Conv + BN + ReLU).

    Memory: sources are processed in chunks (automatic: within ``memory_budget`` bytes of
    pair temporaries), so the peak grows with ``chunk * m``; ``checkpoint=True``
    recomputes each chunk in the backward pass. The first Linear of MLP1 and of ``E_a``
    are evaluated by parts (source + target + distance terms). Chunking does not change
    the result.

    Args:
        dim: feature channels ``C`` (64).
        k_source: source neighbours of the patch-to-patch stage (4, as 3DFlow).
        max_dist_source: bound on the source neighbours, metres; ``None`` for none.
        mlp1, mlp2: MLPs (3DFlow uses ``[2C, C, C]``, ``[2C, C]``: ``[128, 64, 64]``,
            ``[128, 64]`` for C = 64, also Table 2's).
        eps: of the standardisation.
        negative_slope: of the LeakyReLUs (0.1).
        chunk_size: source rows per chunk; ``None`` = automatic.
        memory_budget: bytes for the per-chunk temporaries (automatic chunking).
        checkpoint: activation checkpointing per chunk when gradients are needed.
        knn_backend: :func:`lidarreg_ops.knn_points` backend of the source neighbours.

    Forward:
        as :class:`PWCLOCostVolume`: -> :class:`~lidarreg.layers.bat.BATOutput`, ``fe``
        ``(B, h * w, mlp1[-1])``, zero at invalid sources.
    """

    def __init__(
        self,
        dim: int = 64,
        k_source: int = 4,
        max_dist_source: float | None = None,
        mlp1: Sequence[int] = (128, 64, 64),
        mlp2: Sequence[int] = (128, 64),
        eps: float = 1e-5,
        negative_slope: float = 0.1,
        chunk_size: int | None = None,
        memory_budget: int = DEFAULT_MEMORY_BUDGET,
        checkpoint: bool = False,
        knn_backend: str | None = None,
    ) -> None:
        super().__init__(dim, k_source, max_dist_source, mlp1, mlp2, negative_slope, knn_backend)
        if chunk_size is not None and (not isinstance(chunk_size, int) or isinstance(chunk_size, bool)
                                       or chunk_size < 1):
            raise ValueError(f"chunk_size must be a positive int or None, got {chunk_size!r}")
        if not memory_budget >= 1:
            raise ValueError(f"memory_budget must be positive, got {memory_budget!r}")
        if not eps > 0:
            raise ValueError(f"eps must be positive, got {eps!r}")
        self.eps = float(eps)
        self.chunk_size = chunk_size
        self.memory_budget = int(memory_budget)
        self.checkpoint = bool(checkpoint)
        c, act = self.out_dim, dict(negative_slope=negative_slope)
        self.reverse_enc = make_mlp(dim, (dim,), **act)  # E_r
        #: MLP1 input: e_ij (10), f~_i (C), g~_j (C), R_j (C)
        self.mlp1 = make_mlp(POSITION_CHANNELS + 3 * dim, self.widths, **act)
        self.enc_a = make_mlp(POSITION_CHANNELS, (c,), **act)
        self.attn_a = make_mlp(2 * c, self.attn_widths, last_activation=False, **act)

    def extra_repr(self) -> str:
        return (f"dim={self.dim}, k_source={self.k_source}, max_dist_source={self.max_dist_source}, "
                f"mlp1={self.widths}, mlp2={self.attn_widths}, chunk_size={self.chunk_size}")

    def standardize(self, f: Tensor, mask: Tensor) -> Tensor:
        """``(f - mean_c f) / sqrt(var_c f + eps)`` per token, zero at invalid tokens."""
        return zero_invalid(F.layer_norm(f, (f.shape[-1],), eps=self.eps), mask)

    def backward_reliability(self, fs_n: Tensor, sm: Tensor, ft_n: Tensor, tm: Tensor) -> Tensor:
        """``r_j = max_i (f~_i ⊙ g~_j)`` over the valid sources: ``(B, m, C)``, 0 at invalid
        targets (and everywhere when there is no valid source)."""
        inf = torch.full((), float("inf"), dtype=fs_n.dtype, device=fs_n.device)
        valid = sm.unsqueeze(-1)
        hi = torch.where(valid, fs_n, -inf).amax(1, keepdim=True)  # (B, 1, C)
        lo = torch.where(valid, fs_n, inf).amin(1, keepdim=True)
        any_src = sm.any(1)[:, None, None]
        zero = torch.zeros((), dtype=fs_n.dtype, device=fs_n.device)
        hi, lo = torch.where(any_src, hi, zero), torch.where(any_src, lo, zero)
        return zero_invalid(torch.maximum(ft_n * hi, ft_n * lo), tm)

    def auto_chunk_size(self, B: int, m: int, itemsize: int) -> int:
        """Source rows per chunk that keep the ``B * chunk * m`` pair temporaries within budget."""
        c = self.out_dim
        per_pair = (2 * sum(self.widths) + 4 * c + sum(self.attn_widths) + 4 * c + 16) * itemsize
        return max(1, self.memory_budget // max(1, B * m * per_pair))

    def point_to_patch(self, xs: Tensor, fs: Tensor, sm: Tensor, xt: Tensor, ft: Tensor, tm: Tensor) -> Tensor:
        B, n, C = fs.shape
        m = ft.shape[1]
        fs_n, ft_n = self.standardize(fs, sm), self.standardize(ft, tm)
        R = zero_invalid(self.reverse_enc(self.backward_reliability(fs_n, sm, ft_n, tm)), tm)  # (B, m, C)

        # first Linear of MLP1 on [x, y, y - x, |y - x|, f~_i, g~_j, R_j] and of E_a on [x, y, y - x, |y - x|]
        W, A = self.mlp1[0].weight, self.enc_a[0].weight
        x_, y_, d_, r_ = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 10)
        f_, g_, R_ = slice(10, 10 + C), slice(10 + C, 10 + 2 * C), slice(10 + 2 * C, 10 + 3 * C)
        src_part = F.linear(xs, W[:, x_] - W[:, d_]) + F.linear(fs_n, W[:, f_]) + self.mlp1[0].bias
        tgt_part = F.linear(xt, W[:, y_] + W[:, d_]) + F.linear(ft_n, W[:, g_]) + F.linear(R, W[:, R_])
        ea_src = F.linear(xs, A[:, x_] - A[:, d_]) + self.enc_a[0].bias
        ea_tgt = F.linear(xt, A[:, y_] + A[:, d_])
        w_dist, a_dist = W[:, r_], A[:, r_]

        chunk = self.chunk_size or self.auto_chunk_size(B, max(m, 1), torch.finfo(fs.dtype).bits // 8)
        outs = []
        for a in range(0, n, chunk):
            sl = slice(a, min(n, a + chunk))
            args = (xs[:, sl], src_part[:, sl], ea_src[:, sl], xt, tgt_part, ea_tgt, w_dist, a_dist, tm)
            if self.checkpoint and torch.is_grad_enabled():
                outs.append(_checkpoint(self._pairs, *args, use_reentrant=False))
            else:
                outs.append(self._pairs(*args))
        cost = torch.cat(outs, dim=1) if outs else fs.new_zeros(B, 0, self.out_dim)
        return zero_invalid(cost, sm)

    def _pairs(self, xs: Tensor, src_part: Tensor, ea_src: Tensor, xt: Tensor, tgt_part: Tensor, ea_tgt: Tensor,
               w_dist: Tensor, a_dist: Tensor, tm: Tensor) -> Tensor:
        """``c_i`` of a chunk of sources against all ``m`` targets: ``(B, c, out)``."""
        dist = _safe_norm(xt.unsqueeze(1) - xs.unsqueeze(2))  # (B, c, m, 1)
        h = src_part.unsqueeze(2) + tgt_part.unsqueeze(1) + thin_linear(dist, w_dist)  # (B, c, m, c1)
        h = self.mlp1.forward_from(self.mlp1[1](h), 2)  # the first activation in place on h
        ea = ea_src.unsqueeze(2) + ea_tgt.unsqueeze(1) + thin_linear(dist, a_dist)
        for layer in list(self.enc_a)[1:]:
            ea = layer(ea)
        logits = self.attn_a(torch.cat([ea, h], -1))  # (B, c, m, out)
        w = masked_softmax(logits, tm[:, None, :, None], dim=2)  # over every valid target
        return (w * h).sum(2)
