"""Iterative pose refinement with the PWC structure (RegFormer++ Sec. 3.7, Eq. 16-17, Table 2).

RegFormer++ refines its initial pose ``(q3, t3)`` on levels 2, 1 and 0 with the Pyramid /
Warp / Cost-volume structure of PWCLO-Net (Wang et al., CVPR 2021), on range images:

1. **warp** the source points of level ``l`` with the current pose,
   ``p' = q ⊗ [0, p] ⊗ q^-1 + t``;
2. **re-project** them into the target level image (:func:`lidarreg.reproject`);
3. **attentive cost volume** (:class:`AttentiveCostVolume`) between the warped source and
   the target;
4. **set upconv** (:class:`SetUpConv`) of the coarser level's motion embedding (and of its
   embedding-mask logits) to the level's pixels;
5. a shared MLP on ``cost ⊕ up-sampled embedding ⊕ source features`` gives ``ME_l``;
6. a :class:`lidarreg.PoseHead` gives the residual ``(Δq, Δt)``, composed as
   ``q_l = Δq q_{l+1}``, ``t_l = Δq t_{l+1} Δq^-1 + Δt`` (Eq. 16-17,
   :func:`lidarreg.geometry.compose_qt`).

Levels are numbered as in the paper: 0 finest (16 x 224 for a 64 x 1792 scan), 1 (8 x 112),
2 (4 x 56), 3 coarsest (4 x 28). Every image is channels-last with a bool validity mask;
outputs are exactly zero at invalid pixels, and nothing at an invalid pixel (its xyz or
features, whatever they hold) affects any output at a valid one. See ``docs/refinement.md``.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lidarreg_ops import slot_max, window_select_k

from ..geometry import compose_qt, quat_rotate
from .checks import check_distance, check_positive_int, check_tensor, check_widths, to_pair
from .cost_volume import AttentiveCostVolume
from .helpers import ValidRows, flatten_pixels, make_mlp, pixel_grid, thin_linear, zero_invalid
from .pose import PoseHead
from .procrustes import SOLVERS, ProcrustesPoseHead
from .projection import reproject
from .pyramid import PyramidLevel
from .surfels import block_planes

__all__ = [
    "PLANES",
    "RESIDUALS",
    "PWCPoseRefiner",
    "RefinerOutput",
    "SetUpConv",
    "estimate_row_elevation",
    "source_lattice",
]

def estimate_row_elevation(xyz: Tensor, mask: Tensor) -> Tensor:
    """Elevation of each row of a level image, estimated from its own points.

    The median over the row's valid pixels of ``atan2(z, hypot(x, y))``, in degrees; NaN
    for a row without a valid point. For ring rows this is what
    :attr:`lidarreg.RangeImage.row_elevation` holds; the refiner uses it when a target
    level comes without ``row_elevation``.

    Args:
        xyz: (B, h, w, 3).
        mask: (B, h, w) bool.

    Returns:
        (B, h) float64 degrees.
    """
    x = xyz.detach().double()
    elev = torch.rad2deg(torch.atan2(x[..., 2], torch.hypot(x[..., 0], x[..., 1])))
    ok = mask & torch.isfinite(elev) & (x[..., :2] != 0).any(-1)
    elev = torch.where(ok, elev, torch.full_like(elev, float("nan")))
    return torch.nanmedian(elev, dim=-1).values


#: the ways a refinement level reads its residual pose (``PWCPoseRefiner(residual=...)``)
RESIDUALS = ("regression", "procrustes")

#: where the planes of the Procrustes residual's matches come from (``PWCPoseRefiner(planes=...)``)
PLANES = ("neighbours", "input")


# ---------------------------------------------------------------------------- containers
class RefinerOutput(NamedTuple):
    """What :class:`PWCPoseRefiner` returns.

    Attributes:
        poses: ``[(q_0, t_0), (q_1, t_1), (q_2, t_2), (q_3, t_3)]``, finest first; each q
            (B, 4) unit (w, x, y, z), t (B, 3); index 3 is the input initial pose. Levels
            finer than ``stop_level`` (not computed) repeat the pose of ``stop_level``.
        embeddings: ``[ME_0, ME_1, ME_2, ME_3]``: (B, h_l, w_l, C) motion embeddings, zero at
            invalid pixels; index 3 is the input coarse embedding; None for levels not computed.
    """

    poses: list[tuple[Tensor, Tensor]]
    embeddings: list[Tensor]


# ------------------------------------------------------------------------------ set upconv
class SetUpConv(nn.Module):
    """Up-sample features of a coarse level to the pixels of a finer one (FlowNet3D, PWCLO-Net).

    For each valid fine pixel ``(r, c)`` with point ``p_i``: the ``k`` nearest valid coarse
    points ``p_j`` (features ``g_j``) within ``max_dist`` in a ``kernel`` window of the
    coarse xyz image around pixel ``(r // sh, c // sw)``::

        u_i = MLP2(max_j MLP(g_j ⊕ (p_j - p_i)) ⊕ f_i)

    with the max over valid neighbours only (0 when there is none). RegFormer++ Table 2:
    ``K = 8``, MLPs ``[128, 64], [64]``; window 7 x 15 and 9 / 6 / 3 m at levels 2 / 1 / 0
    (reference code). Both images must be in the same frame (the refiner uses the source
    frame: a rigid warp does not change the neighbourhoods).

    Args:
        coarse_channels: channels of the coarse features ``g``.
        fine_channels: channels of the fine features ``f`` (0 for none).
        kernel: odd (h, w) window in the coarse image.
        k: neighbours.
        max_dist: distance bound in metres, None for none.
        mlp: widths of the first MLP (LeakyReLU after each layer).
        mlp2: widths of MLP2 (LeakyReLU after each layer); ``()`` outputs the concatenation.
        stride: (sh, sw) fine pixels per coarse pixel, or None to infer it from the shapes
            (they must then divide).
        wrap: wrap windows around the azimuth seam.
        backend: backend of :func:`lidarreg_ops.window_select_k`.

    Shapes (``forward``):
        coarse_xyz (B, hc, wc, 3), coarse_feat (B, hc, wc, Cc), coarse_mask (B, hc, wc) bool,
        fine_xyz (B, hf, wf, 3), fine_feat (B, hf, wf, Cf) or None, fine_mask (B, hf, wf) bool
        -> (B, hf, wf, ``out_channels``), zero at invalid fine pixels. ``neighbours``
        (optional, keyword): the (B, hf, wf, k) indices of :meth:`neighbours` when the caller
        has them already (the refiner's two set upconvs of a level share one search).

    The first Linear of MLP acts on ``g_j ⊕ (p_j - p_i)``, which is affine in the coarse
    point and the fine point separately: it is evaluated once per coarse pixel
    (``W [g_j, p_j] + b``) and once per fine pixel (``W_p p_i``), and the neighbourhoods
    gather its output, not its input (the same function; the products on the
    ``k x hf x wf`` rows were most of a set upconv's time).
    """

    def __init__(
        self,
        coarse_channels: int,
        fine_channels: int,
        kernel: int | Sequence[int] = (7, 15),
        k: int = 8,
        max_dist: float | None = None,
        mlp: Sequence[int] = (128, 64),
        mlp2: Sequence[int] = (64,),
        stride: int | Sequence[int] | None = None,
        *,
        wrap: bool = True,
        backend: str | None = None,
        negative_slope: float = 0.1,
    ) -> None:
        super().__init__()
        for name, v in (("coarse_channels", coarse_channels), ("fine_channels", fine_channels)):
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"{name} must be an int >= 0, got {v!r}")
        self.coarse_channels, self.fine_channels = coarse_channels, fine_channels
        self.kernel = to_pair(kernel, "kernel", odd=True)
        self.k = check_positive_int(k, "k")
        self.max_dist = check_distance(max_dist, "max_dist")
        self.stride = None if stride is None else to_pair(stride, "stride")
        m1 = check_widths(mlp, "mlp")
        m2 = check_widths(mlp2, "mlp2", allow_empty=True)
        self.wrap = bool(wrap)
        self.backend = backend
        self.mlp = make_mlp(coarse_channels + 3, m1, negative_slope=negative_slope)
        self.mlp2 = make_mlp(m1[-1] + fine_channels, m2, negative_slope=negative_slope)
        self.out_channels = m2[-1] if m2 else m1[-1] + fine_channels

    def extra_repr(self) -> str:
        return (f"coarse_channels={self.coarse_channels}, fine_channels={self.fine_channels}, kernel={self.kernel}, "
                f"k={self.k}, max_dist={self.max_dist}, stride={self.stride}")

    def resolve_stride(self, coarse_hw: tuple[int, int], fine_hw: tuple[int, int]) -> tuple[int, int]:
        """The (sh, sw) used for these shapes (the explicit one, or fine // coarse)."""
        if self.stride is not None:
            return self.stride
        (hc, wc), (hf, wf) = coarse_hw, fine_hw
        if hf % hc or wf % wc:
            raise ValueError(f"cannot infer the stride: the fine image {fine_hw} is not a multiple of the coarse "
                             f"image {coarse_hw}; pass stride=(sh, sw)")
        return (hf // hc, wf // wc)

    def forward(self, coarse_xyz: Tensor, coarse_feat: Tensor, coarse_mask: Tensor, fine_xyz: Tensor,
                fine_feat: Tensor | None, fine_mask: Tensor, *, neighbours: Tensor | None = None) -> Tensor:
        check_tensor(coarse_xyz, "coarse_xyz", "(B, hc, wc, 3)", ndim=4, last=3)
        B, hc, wc, _ = coarse_xyz.shape
        check_tensor(coarse_feat, "coarse_feat", f"({B}, {hc}, {wc}, {self.coarse_channels})", ndim=4)
        if coarse_feat.shape != (B, hc, wc, self.coarse_channels):
            raise ValueError(f"coarse_feat must have shape ({B}, {hc}, {wc}, {self.coarse_channels}), "
                             f"got {tuple(coarse_feat.shape)}")
        check_tensor(coarse_mask, "coarse_mask", f"({B}, {hc}, {wc})", ndim=3)
        if coarse_mask.dtype != torch.bool or coarse_mask.shape != (B, hc, wc):
            raise ValueError(f"coarse_mask must be bool of shape ({B}, {hc}, {wc}), got "
                             f"{tuple(coarse_mask.shape)} {coarse_mask.dtype}")
        check_tensor(fine_xyz, "fine_xyz", f"({B}, hf, wf, 3)", ndim=4, last=3)
        if fine_xyz.shape[0] != B or fine_xyz.dtype != coarse_xyz.dtype:
            raise ValueError(f"fine_xyz must have batch size {B} and dtype {coarse_xyz.dtype}, got "
                             f"{tuple(fine_xyz.shape)} {fine_xyz.dtype}")
        hf, wf = fine_xyz.shape[1:3]
        check_tensor(fine_mask, "fine_mask", f"({B}, {hf}, {wf})", ndim=3)
        if fine_mask.dtype != torch.bool or fine_mask.shape != (B, hf, wf):
            raise ValueError(f"fine_mask must be bool of shape ({B}, {hf}, {wf}), got "
                             f"{tuple(fine_mask.shape)} {fine_mask.dtype}")
        if self.fine_channels:
            check_tensor(fine_feat, "fine_feat", f"({B}, {hf}, {wf}, {self.fine_channels})", ndim=4)
            if fine_feat.shape != (B, hf, wf, self.fine_channels):
                raise ValueError(f"fine_feat must have shape ({B}, {hf}, {wf}, {self.fine_channels}), "
                                 f"got {tuple(fine_feat.shape)}")
        elif fine_feat is not None and fine_feat.shape[-1] != 0:
            raise ValueError(f"fine_feat must be None (fine_channels=0), got shape {tuple(fine_feat.shape)}")
        if neighbours is None:
            neighbours = self.neighbours(coarse_xyz, coarse_mask, fine_xyz, fine_mask)
        elif neighbours.shape != (B, hf, wf, self.k) or neighbours.dtype != torch.int64:
            raise ValueError(f"neighbours must be int64 of shape ({B}, {hf}, {wf}, {self.k}) "
                             f"(SetUpConv.neighbours), got {tuple(neighbours.shape)} {neighbours.dtype}")

        # MLP(g_j ⊕ (p_j - p_i)): the first Linear is affine, so it runs on the coarse points
        # before the gather (W [g_j, p_j] + b) and on the fine points (W_p p_i), instead of
        # on every (point, neighbour) row
        first = self.mlp[0]
        cc = self.coarse_channels
        coarse_in = torch.cat([zero_invalid(coarse_feat, coarse_mask), zero_invalid(coarse_xyz, coarse_mask)], -1)
        y = F.linear(flatten_pixels(coarse_in), first.weight, first.bias)  # (B, hc * wc, m)
        rows = ValidRows(fine_mask)  # the neighbourhoods of the valid fine pixels only
        z = thin_linear(rows.take(fine_xyz), -first.weight[:, cc:])  # -W_p p_i: (n, m)
        nbrs = rows.neighbours(neighbours, hc * wc)  # (n, k)
        # empty slots repeat the first valid neighbour: the max over the slots is then the max over
        # the valid neighbours, with no masking pass (and their gradients add up to the same)
        nb = nbrs >= 0
        first_nbr = nbrs.gather(-1, nb.to(torch.uint8).argmax(-1, keepdim=True))
        h = rows.gather(y, torch.where(nb, nbrs, first_nbr)).add_(z.unsqueeze(-2))  # (n, k, m): a fresh tensor, added in place
        h = self.mlp[1](h)  # in place
        # max with the index of the winner: its backward writes the gradient to the winners
        # (amax's spreads it over ties, an (n, k, C) comparison; ties here are the repeats);
        # slot_max is torch.max(dim=-2) in one pass
        h = slot_max(self.mlp.forward_from(h, 2))[0]  # (n, C)
        h = rows.scatter(torch.where(nb.any(-1, keepdim=True), h, torch.zeros((), dtype=h.dtype, device=h.device)))
        if self.fine_channels:
            h = torch.cat([h, zero_invalid(fine_feat, fine_mask)], -1)
        return zero_invalid(self.mlp2(h), fine_mask)

    def neighbours(self, coarse_xyz: Tensor, coarse_mask: Tensor, fine_xyz: Tensor, fine_mask: Tensor) -> Tensor:
        """The coarse neighbours of every fine pixel: (B, hf, wf, k) flat indices ``row * wc + col``
        into the coarse image, nearest first, -1 padded (all -1 at invalid fine pixels).

        Depends on the positions only, so two set upconvs with the same window, ``k`` and
        ``max_dist`` on the same images can share it (``forward(..., neighbours=...)``).
        """
        B, hc, wc, _ = coarse_xyz.shape
        hf, wf = fine_xyz.shape[1:3]
        sh, sw = self.resolve_stride((hc, wc), (hf, wf))
        xc = zero_invalid(coarse_xyz, coarse_mask)
        xf = zero_invalid(fine_xyz, fine_mask)
        grid = pixel_grid(B, hf, wf, xf.device)
        centers = torch.stack([(grid[..., 0] // sh).clamp(max=hc - 1), (grid[..., 1] // sw).clamp(max=wc - 1)], -1)
        query = torch.where(fine_mask[..., None], xf.detach(), torch.full_like(xf, float("nan")))
        idx, _ = window_select_k(xc.detach(), centers, query, kernel=self.kernel, k=self.k, max_dist=self.max_dist,
                                 wrap=self.wrap, backend=self.backend)
        return idx


# -------------------------------------------------------------------------------- refiner
def source_lattice(h: int, w: int, n: int, device=None) -> Tensor:
    """(h, w) bool: the pixels ``(row + col) % n == 0``, one in ``n`` on a diagonal lattice
    (every row and every column keeps ``1 / n`` of its pixels when ``n`` divides the width)."""
    r = torch.arange(h, device=device)[:, None]
    c = torch.arange(w, device=device)[None]
    return (r + c) % int(n) == 0


def _per_level(value, name: str, parse, *, pair: bool = False) -> tuple:
    """A value for each refined level (0, 1, 2): one value, or a sequence of three.

    With ``pair``, a sequence of two ints is one (h, w) size, not two levels.
    """
    if isinstance(value, (list, tuple)):
        if pair and len(value) == 2 and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            return (parse(value, name),) * 3
        if len(value) != 3:
            raise ValueError(f"{name} must be one value or a sequence of 3 (levels 0, 1, 2), got {value!r}")
        return tuple(parse(v, f"{name}[{i}]") for i, v in enumerate(value))
    return (parse(value, name),) * 3


class PWCPoseRefiner(nn.Module):
    """Iterative pose refinement on levels 2, 1, 0 (RegFormer++ Sec. 3.7, Eq. 16-17, Table 2).

    The PWC structure of PWCLO-Net on range images: warp, re-project, attentive cost volume,
    set upconv, embedding MLP, embedding mask and residual pose head per level (see the
    module docstring and ``docs/refinement.md``). Per-level arguments take one value for
    all levels or a sequence for levels ``(0, 1, 2)``, finest first.

    Args:
        channels: feature channels ``(C0, C1, C2, C3)`` of levels 0..3: C0..C2 those of the
            source/target pyramid levels, C3 those of the coarse embedding ``ME3``.
        windows_target: cost-volume window into the target ((11, 41), (7, 25), (5, 15)).
        k_target: cost-volume neighbours in the target; default ``(10, 6, 6)`` from Table 2
            ("4, 10" at level 0, "4, 6" at levels 1, 2; the RegFormer reference code uses 6).
        window_source: cost-volume window in the source (3, 5).
        k_source: cost-volume neighbours in the source (4).
        max_dist_source: bound in the source, metres ((1.0, 2.0, 4.5)).
        cost_mlp1, cost_mlp2: cost-volume MLPs ([128, 64, 64], [128, 64]).
        upconv_window, upconv_k, upconv_max_dist: set upconv (7 x 15, 8, (3.0, 6.0, 9.0) m).
        upconv_mlp, upconv_mlp2: set upconv MLPs ([128, 64], [64]).
        embedding_mlp: shared MLP for ``ME_l`` ([128, 64]).
        head_mlp, head_fc_hidden, head_dropout: :class:`PoseHead` settings.
        strides: (sh, sw) from level l+1 to level l, per level, or None to infer them from
            the input shapes (for 16x224 / 8x112 / 4x56 / 4x28: (2, 2), (2, 2), (1, 2)).
        embedding_mask: up-sample the coarser level's attention logits by a second set
            upconv and feed them to the level's pose head (PWCLO-Net's hierarchical embedding
            mask). False: the head sees ``ME_l ⊕ F_l`` only.
        detach_pose: stop gradients from flowing from a level's pose into the coarser poses
            (through the warp and the composition). Default False, as PWCLO-Net and the
            RegFormer code: every level is supervised anyway, and the finer levels' losses
            also train the coarser estimates.
        residual: how a level reads its residual pose. ``"regression"`` (the paper, Eq.
            13-15): a :class:`lidarreg.PoseHead` regresses ``(Δq, Δt)`` from the pooled
            ``ME_l``. ``"procrustes"``: the cost volume also gives every warped source point a
            soft correspondence among its target neighbours (``AttentiveCostVolume(matches=
            True)``), and a :class:`lidarreg.ProcrustesPoseHead` solves the weighted
            Procrustes problem between them, with confidences from ``ME_l`` (not in the
            paper; ``docs/refinement.md``).
        match_radius: with ``residual="procrustes"``, the target neighbours farther than this
            (metres) from a warped point take no part in its match (None: no bound).
        match_tangent: with ``residual="procrustes"``, the initial in-plane gain of the matches
            (1: point-to-point, near 0: point-to-plane; ``AttentiveCostVolume``).
        solver: with ``residual="procrustes"``, how the heads solve for the residual
            (:data:`lidarreg.layers.procrustes.SOLVERS`: ``"kabsch"`` or ``"point_to_plane"``).
        robust_scale: with ``residual="procrustes"``, the initial scale (metres, per level) of
            the heads' robust weights on the matches' distances to their planes, or None.
        area_range: with ``residual="procrustes"``, weigh each match by the surface its pixel
            covers: the heads' confidences times ``min(|p|, area_range)^2 / area_range^2``
            of the warped point's range (metres, per level), or None (pixels count alike; a
            moving object next to the sensor then fills a large part of the image and of the
            solve).
        planes: with ``residual="procrustes"``, where the matches' planes come from
            (:data:`PLANES`): ``"neighbours"``, the covariance of each match's target
            neighbours at the level; ``"input"``, each target level point's plane fitted to the
            dense target image it was sampled from (:func:`lidarreg.layers.surfels.block_planes`;
            ``forward`` then needs ``target_image``).
        plane_radius: with ``planes="input"``, the radius (metres, per level) of the image
            points that fit a level point's plane.
        plane_min_rows: with ``planes="input"``, the image rows (rings) those points must span
            for a plane (per level; ``block_planes(min_rows=...)``): two at level 0, where a
            one-ring plane tilts the consecutive-scan poses; one at levels 1 and 2, whose wider
            radius spans several rings anyway and whose one-ring planes keep a narrow scan's
            steps constrained (docs/refinement.md).
        source_keep: the level's cost volume, set upconvs and pose head run on one source pixel
            in ``source_keep`` (per level; 1: every pixel): the pixels ``(row + col) %
            source_keep == 0``, a diagonal lattice that keeps pixels in every row and column
            (:func:`source_lattice`); the others count as invalid at that level and at the
            next finer level's set upconv. The cost of a level is about proportional to its
            source pixels; the target keeps all its pixels (docs/refinement.md, "Speed").
        max_step: ``(metres, degrees)`` or None: in inference a level's residual that moves the
            pose more than this (or turns it more) is not applied, and the level keeps its start
            (a trust region: the refiner corrects the small offsets it was trained on, and a larger
            step is an extrapolation; None: every residual is applied). Not in the paper.
        wrap: wrap windows around the azimuth seam.
        backend: backend of :func:`lidarreg_ops.window_select_k`.

    Shapes (``forward``):
        source, target: sequences of :class:`PyramidLevel` for levels 0, 1, 2 (finest first;
            a fourth entry is ignored), channels C0..C2. Target levels should carry
            ``row_elevation``; without it it is estimated from the level's points
            (:func:`estimate_row_elevation`).
        coarse: :class:`PyramidLevel` at level 3 of the **source**: xyz (B, h3, w3, 3),
            feat = ME3 (B, h3, w3, C3), mask.
        q3 (B, 4), t3 (B, 3): the initial pose (source -> target).
        coarse_logits: optional (B, h3, w3, C3) attention logits of the initial pose head
            (``PoseHead(..., return_logits=True)``) for the embedding mask; None means zero
            logits (a uniform mask at level 3).
        stop_level: the finest level computed (0: all; a network that outputs level 2 needs
            no levels 1 and 0 in inference).
        Returns :class:`RefinerOutput` ``(poses, embeddings)``, finest first.
    """

    def __init__(
        self,
        channels: Sequence[int] = (16, 32, 64, 64),
        *,
        windows_target=((11, 41), (7, 25), (5, 15)),
        k_target=(10, 6, 6),
        window_source=(3, 5),
        k_source=4,
        max_dist_source=(1.0, 2.0, 4.5),
        cost_mlp1: Sequence[int] = (128, 64, 64),
        cost_mlp2: Sequence[int] = (128, 64),
        upconv_window=(7, 15),
        upconv_k=8,
        upconv_max_dist=(3.0, 6.0, 9.0),
        upconv_mlp: Sequence[int] = (128, 64),
        upconv_mlp2: Sequence[int] = (64,),
        embedding_mlp: Sequence[int] = (128, 64),
        head_mlp: Sequence[int] = (128, 64),
        head_fc_hidden: int | None = None,
        head_dropout: float = 0.0,
        strides=None,
        embedding_mask: bool = True,
        detach_pose: bool = False,
        residual: str = "regression",
        match_radius=None,
        match_tangent=1.0,
        solver: str = "kabsch",
        robust_scale=None,
        area_range=None,
        planes: str = "neighbours",
        plane_radius=(0.5, 1.0, 2.0),
        plane_min_rows=(2, 1, 1),
        source_keep=1,
        max_step=None,
        wrap: bool = True,
        backend: str | None = None,
    ) -> None:
        super().__init__()
        if residual not in RESIDUALS:
            raise ValueError(f"residual must be one of {', '.join(map(repr, RESIDUALS))}, got {residual!r}")
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(map(repr, SOLVERS))}, got {solver!r}")
        if planes not in PLANES:
            raise ValueError(f"planes must be one of {', '.join(map(repr, PLANES))}, got {planes!r}")
        procrustes_only = dict(solver=solver != "kabsch", robust_scale=robust_scale is not None,
                               area_range=area_range is not None, planes=planes != "neighbours")
        for name, changed in procrustes_only.items():
            if changed and residual != "procrustes":
                raise ValueError(f"{name} applies to residual='procrustes' only (got residual={residual!r})")
        self.residual = residual
        self.solver, self.planes = solver, planes
        self.robust_scale = _per_level(robust_scale, "robust_scale", check_distance)
        self.area_range = _per_level(area_range, "area_range", check_distance)
        self.plane_radius = _per_level(plane_radius, "plane_radius", check_distance)
        self.plane_min_rows = _per_level(plane_min_rows, "plane_min_rows", check_positive_int)
        self.source_keep = _per_level(source_keep, "source_keep", check_positive_int)
        if max_step is not None:
            try:
                max_t, max_r = (float(v) for v in max_step)
            except (TypeError, ValueError):
                raise TypeError(f"max_step must be None or (metres, degrees), got {max_step!r}") from None
            if not (max_t > 0 and max_r > 0):
                raise ValueError(f"max_step must be positive (metres, degrees), got {max_step!r}")
            max_step = (max_t, max_r)
        self.max_step = max_step
        self.wrap = bool(wrap)
        self.match_radius = _per_level(match_radius, "match_radius", check_distance)
        self.match_tangent = _per_level(match_tangent, "match_tangent", lambda v, n: float(v))
        try:
            ch = tuple(int(c) for c in channels)
        except (TypeError, ValueError):
            raise TypeError(f"channels must be a sequence of 4 ints (levels 0..3), got {channels!r}") from None
        if len(ch) != 4 or any(c < 1 for c in ch):
            raise ValueError(f"channels must be 4 positive ints (C0, C1, C2, C3 = channels of ME3), got {channels!r}")
        self.channels = ch
        odd = lambda v, n: to_pair(v, n, odd=True)  # noqa: E731
        self.windows_target = _per_level(windows_target, "windows_target", odd, pair=True)
        self.k_target = _per_level(k_target, "k_target", check_positive_int)
        self.window_source = _per_level(window_source, "window_source", odd, pair=True)
        self.k_source = _per_level(k_source, "k_source", check_positive_int)
        self.max_dist_source = _per_level(max_dist_source, "max_dist_source", check_distance)
        self.upconv_window = _per_level(upconv_window, "upconv_window", odd, pair=True)
        self.upconv_k = _per_level(upconv_k, "upconv_k", check_positive_int)
        self.upconv_max_dist = _per_level(upconv_max_dist, "upconv_max_dist", check_distance)
        if strides is None:
            self.strides = (None, None, None)
        else:
            self.strides = _per_level(strides, "strides", lambda v, n: None if v is None else to_pair(v, n), pair=True)
        emb = check_widths(embedding_mlp, "embedding_mlp")
        E = emb[-1]
        if check_widths(head_mlp, "head_mlp")[-1] != E:
            raise ValueError(f"head_mlp must end with embedding_mlp[-1]={E} (one weight per embedding channel), "
                             f"got {tuple(head_mlp)}")
        self.embedding_channels = E
        self.embedding_mask = bool(embedding_mask)
        self.detach_pose = bool(detach_pose)

        self.cost = nn.ModuleList()
        self.upconv = nn.ModuleList()
        self.mask_upconv = nn.ModuleList() if self.embedding_mask else None
        self.embed = nn.ModuleList()
        self.head = nn.ModuleList()
        for lv in range(3):  # index = level
            c = ch[lv]
            coarse_c = ch[3] if lv == 2 else E
            cv = AttentiveCostVolume(c, self.windows_target[lv], self.k_target[lv], self.window_source[lv],
                                     self.k_source[lv], self.max_dist_source[lv], cost_mlp1, cost_mlp2,
                                     matches=residual == "procrustes", match_radius=self.match_radius[lv],
                                     match_tangent=self.match_tangent[lv],
                                     match_normals=solver != "kabsch" or self.robust_scale[lv] is not None,
                                     wrap=wrap, backend=backend)
            up_args = dict(kernel=self.upconv_window[lv], k=self.upconv_k[lv], max_dist=self.upconv_max_dist[lv],
                           mlp=upconv_mlp, mlp2=upconv_mlp2, stride=self.strides[lv], wrap=wrap, backend=backend)
            up = SetUpConv(coarse_c, c, **up_args)
            self.cost.append(cv)
            self.upconv.append(up)
            self.embed.append(make_mlp(cv.out_channels + up.out_channels + c, emb))
            head_feat = c
            if self.embedding_mask:
                mup = SetUpConv(coarse_c, c, **up_args)
                self.mask_upconv.append(mup)
                head_feat += mup.out_channels
            if residual == "procrustes":
                self.head.append(ProcrustesPoseHead(E, head_feat, head_mlp, solver=solver,
                                                    robust_scale=self.robust_scale[lv],
                                                    area_range=self.area_range[lv]))
            else:
                self.head.append(PoseHead(E, head_feat, head_mlp, fc_hidden=head_fc_hidden, dropout=head_dropout))

    # ------------------------------------------------------------------ checks
    def _check_inputs(self, source, target, coarse, q3, t3, coarse_logits) -> None:
        for name, pyr in (("source", source), ("target", target)):
            if not isinstance(pyr, (list, tuple)) or len(pyr) not in (3, 4):
                raise ValueError(f"{name} must be a sequence of 3 (or 4) PyramidLevel for levels 0, 1, 2, "
                                 f"got {type(pyr).__name__}{'' if not hasattr(pyr, '__len__') else f' of {len(pyr)}'}")
            for lv in range(3):
                if not isinstance(pyr[lv], PyramidLevel):
                    raise TypeError(f"{name}[{lv}] must be a PyramidLevel, got {type(pyr[lv]).__name__}")
                if pyr[lv].channels != self.channels[lv]:
                    raise ValueError(f"{name}[{lv}].feat must have {self.channels[lv]} channels (channels[{lv}]), "
                                     f"got {pyr[lv].channels}")
        if not isinstance(coarse, PyramidLevel):
            raise TypeError(f"coarse must be a PyramidLevel (level-3 source xyz, ME3, mask), "
                            f"got {type(coarse).__name__}")
        if coarse.channels != self.channels[3]:
            raise ValueError(f"coarse.feat (ME3) must have {self.channels[3]} channels (channels[3]), "
                             f"got {coarse.channels}")
        B = coarse.xyz.shape[0]
        named = [(f"source[{i}]", source[i]) for i in range(3)] + [(f"target[{i}]", target[i]) for i in range(3)]
        for name, lvl in named:
            if lvl.xyz.shape[0] != B:
                raise ValueError(f"batch size mismatch: coarse has B={B}, {name} has B={lvl.xyz.shape[0]}")
            if lvl.xyz.dtype != coarse.xyz.dtype:
                raise TypeError(f"{name}.xyz has dtype {lvl.xyz.dtype}, coarse.xyz has {coarse.xyz.dtype}")
        for name, v, n in (("q3", q3, 4), ("t3", t3, 3)):
            if not isinstance(v, Tensor):
                raise TypeError(f"{name} must be a torch.Tensor of shape ({B}, {n}), got {type(v).__name__}")
            if v.shape != (B, n):
                raise ValueError(f"{name} must have shape ({B}, {n}), got {tuple(v.shape)}")
        if coarse_logits is not None:
            shape = (*coarse.xyz.shape[:3], self.channels[3])
            if not isinstance(coarse_logits, Tensor) or coarse_logits.shape != shape:
                raise ValueError(f"coarse_logits must be None or a tensor of shape {shape}, got "
                                 f"{getattr(coarse_logits, 'shape', type(coarse_logits).__name__)}")

    # ----------------------------------------------------------------- forward
    def warp(self, xyz: Tensor, mask: Tensor, q: Tensor, t: Tensor) -> Tensor:
        """``q ⊗ [0, p] ⊗ q^-1 + t`` of a (B, h, w, 3) image; (B, 4), (B, 3) pose; 0 where invalid."""
        B, h, w, _ = xyz.shape
        warped = quat_rotate(q, flatten_pixels(zero_invalid(xyz, mask))) + t.unsqueeze(1)
        return zero_invalid(warped.reshape(B, h, w, 3), mask)

    def forward(
        self,
        source: Sequence[PyramidLevel],
        target: Sequence[PyramidLevel],
        coarse: PyramidLevel,
        q3: Tensor,
        t3: Tensor,
        *,
        coarse_logits: Tensor | None = None,
        stop_level: int = 0,
        target_image: tuple[Tensor, Tensor] | None = None,
    ) -> RefinerOutput:
        """Refine the initial pose level by level, from level 2 to ``stop_level`` (Eq. 16-17).

        Args:
            source: :class:`PyramidLevel` of levels 0, 1, 2 of the source, finest first
                (xyz ``(B, h_l, w_l, 3)``, feat ``(B, h_l, w_l, C_l)``, mask; a fourth is ignored).
            target: the same levels of the target (with ``row_elevation`` where known).
            coarse: level 3 of the source with ``feat = ME_3`` ``(B, h3, w3, C3)``.
            q3: ``(B, 4)`` initial rotation, unit quaternion (w, x, y, z), source -> target.
            t3: ``(B, 3)`` initial translation.
            coarse_logits: ``(B, h3, w3, C3)`` attention logits of the initial pose head, or
                None (zero logits).
            stop_level: the finest level computed (0: all).
            target_image: ``(xyz (B, H, W, 3), mask (B, H, W))``, the dense target image the
                target levels were sampled from (needed with ``planes="input"``).

        Returns:
            :class:`RefinerOutput`: ``poses`` ``[(q_l, t_l)]`` and ``embeddings`` ``[ME_l]``,
            finest first.
        """
        self._check_inputs(source, target, coarse, q3, t3, coarse_logits)
        if self.planes == "input":
            if target_image is None:
                raise ValueError("planes='input' needs target_image=(xyz (B, H, W, 3), mask (B, H, W))")
            if not (isinstance(target_image, (tuple, list)) and len(target_image) == 2):
                raise TypeError(f"target_image must be a pair (xyz, mask), got {type(target_image).__name__}")
        if stop_level not in (0, 1, 2, 3):
            raise ValueError(f"stop_level must be 0, 1, 2 or 3, got {stop_level!r}")
        poses: list = [None, None, None, (q3, t3)]
        embeddings: list = [None, None, None, coarse.feat]
        prev = coarse
        prev_emb = zero_invalid(coarse.feat, coarse.mask)
        prev_logits = (torch.zeros_like(prev_emb) if coarse_logits is None
                       else zero_invalid(coarse_logits, coarse.mask))
        q, t = q3, t3
        for lv in (2, 1, 0):
            if lv < stop_level:  # not computed: the finer levels repeat the pose of stop_level
                poses[lv], embeddings[lv] = (q, t), None
                continue
            src, tgt = source[lv], target[lv]
            if self.source_keep[lv] > 1:  # one source pixel in source_keep takes part
                keep = source_lattice(*src.mask.shape[1:], self.source_keep[lv], src.mask.device)
                src = PyramidLevel(xyz=src.xyz, feat=src.feat, mask=src.mask & keep, row_elevation=src.row_elevation)
            if self.detach_pose:
                q, t = q.detach(), t.detach()
            # 1-2. warp the source points and re-project them into the target image
            warped = self.warp(src.xyz, src.mask, q, t)
            row_elev = tgt.row_elevation if tgt.row_elevation is not None else \
                estimate_row_elevation(tgt.xyz, tgt.mask)
            B, h, w, _ = warped.shape
            pixels = reproject(flatten_pixels(warped), row_elev, tgt.shape[1]).reshape(B, h, w, 2)
            # 3. attentive cost volume
            planes = None
            if self.planes == "input":
                planes = block_planes(*target_image, tgt.xyz, tgt.mask, radius=self.plane_radius[lv],
                                      min_rows=self.plane_min_rows[lv], wrap=self.wrap)
            cv = self.cost[lv](src, tgt, warped, pixels, target_planes=planes)
            if self.residual == "procrustes":
                cv, corr, mass, normal = cv.cost, cv.corr, cv.mass, cv.normal  # mass: 0 where no match
            # 4. set upconv of the coarser embedding (source frame); the mask upconv searches
            # the same neighbourhoods
            nbrs = self.upconv[lv].neighbours(prev.xyz, prev.mask, src.xyz, src.mask)
            up = self.upconv[lv](prev.xyz, prev_emb, prev.mask, src.xyz, src.feat, src.mask, neighbours=nbrs)
            # 5. motion embedding ME_l
            fs = zero_invalid(src.feat, src.mask)
            me = zero_invalid(self.embed[lv](torch.cat([cv, up, fs], -1)), src.mask)
            # 6. residual pose with the embedding mask, Eq. 16-17
            head_feat = fs
            if self.embedding_mask:
                mup = self.mask_upconv[lv](prev.xyz, prev_logits, prev.mask, src.xyz, src.feat, src.mask,
                                           neighbours=nbrs)
                head_feat = torch.cat([fs, mup], -1)
            if self.residual == "procrustes":  # Δ maps the warped points onto their matches
                dq, dt, logits = self.head[lv](flatten_pixels(me), flatten_pixels(head_feat), src.mask.flatten(1),
                                               flatten_pixels(warped), flatten_pixels(corr), mass.flatten(1),
                                               normal=None if normal is None else flatten_pixels(normal),
                                               return_logits=True)
                logits = logits.reshape(me.shape)
            else:
                dq, dt, logits = self.head[lv](me, head_feat, src.mask, return_logits=True)
            if self.max_step is not None and not self.training:  # a correction past the trust region is not made
                dq, dt = _within_step(dq, dt, *self.max_step)
            q, t = compose_qt(dq, dt, q, t)
            poses[lv] = (q, t)
            embeddings[lv] = me
            prev, prev_emb, prev_logits = src, me, logits
        return RefinerOutput(poses, embeddings)


def _within_step(dq: Tensor, dt: Tensor, max_t: float, max_r_deg: float) -> tuple[Tensor, Tensor]:
    """The residuals (B, 4), (B, 3), with the identity instead where the residual moves more than
    ``max_t`` metres or turns more than ``max_r_deg`` degrees (or is not finite)."""
    angle = 2.0 * torch.atan2(dq[:, 1:].norm(dim=-1), dq[:, 0].abs())
    big = ~((dt.norm(dim=-1) <= max_t) & (angle <= math.radians(max_r_deg)))[:, None]
    return torch.where(big, dq.new_tensor([1.0, 0.0, 0.0, 0.0]), dq), torch.where(big, 0.0, dt)
