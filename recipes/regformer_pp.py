"""RegFormer++ (and RegFormer) composed from the lidarreg layers; reads like Fig. 2.

    source, target ──RangeProjection──▶ range images (x, y, z per pixel) + masks
        ──backbone (shared weights)──▶ pyramids, levels 0..3 (16x224 .. 4x28)
        ──association (BAT: self/cross window attention, all-to-all)──▶ FE at level 3
        ──FeatureOT (RegFormer++ only)──▶ ME = FE ⊕ FE_trans ⊕ SF
        ──PoseHead──▶ (q3, t3) [──BEVPoseSearch (coarse_pose="bev_search")──▶ (q3, t3)]
        ──PWCPoseRefiner (levels 2, 1, 0)──▶ (q0, t0) ──▶ 4x4

There is no model code here beyond the composition: every box is a layer of
:mod:`lidarreg`, chosen and sized by :class:`recipes.RegFormerConfig`.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from einops import rearrange
from torch import Tensor, nn

from lidarreg.geometry import compose_qt, se3_from_qt, se3_to_qt
from lidarreg.layers import (BEVPoseSearch, FeatureOT, PoseHead, ProcrustesPoseHead, PWCPoseRefiner, PyramidLevel, RangeImage,
                             RangeProjection, RegistrationLoss, log_sinkhorn, soft_correspondences)
from lidarreg.layers.bev_search import pad_clouds
from lidarreg.layers.confidence import PoseConfidence
from lidarreg.layers.free_space import FreeSpaceCheck
from lidarreg.models import ModelSpec, RegistrationModel, RegistrationOutput, model_spec

from .configs import RegFormerConfig
from .parts import association_channels, build_association, build_backbone, part_modules

__all__ = ["RegFormer"]


def _flat(x: Tensor) -> Tensor:
    return rearrange(x, "b h w c -> b (h w) c")


class RegFormer(RegistrationModel, nn.Module):
    """A RegFormer / RegFormer++ network built from a :class:`RegFormerConfig`.

    ``model(source, target)`` takes a batch: two lists of (N_i, 3+) point tensors or
    arrays (x, y, z first), or two :class:`lidarreg.RangeImage`, and returns a
    :class:`lidarreg.RegistrationOutput` (the model protocol, ``docs/models.md``).
    ``model.register(source, target)`` registers one pair and returns its (4, 4).
    ``model.loss(output, T_gt)`` is the multi-level loss of Sec. 3.8 (its learnable
    weights k_t, k_r are parameters of the model).
    """

    def __init__(self, config: RegFormerConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.projection = RangeProjection(c.sensor, rows=c.rows, backend=c.ops_backend)
        self.backbone = build_backbone(c)
        ch = self.backbone.channels
        self.association = build_association(c, ch[3])
        fe_channels = association_channels(self.association, ch[3])
        self.feature_ot = (
            FeatureOT(ch[3], fe_channels, eps=c.ot_eps, iters=c.ot_iters, use_sf=c.ot_sf, use_fe_trans=c.ot_fe_trans)
            if c.feature_ot else None
        )
        me_channels = self.feature_ot.out_channels if self.feature_ot is not None else fe_channels
        head_mlp = tuple(c.head_mlp[:-1]) + (me_channels,)
        if c.pose_head == "procrustes":
            self.pose_head = ProcrustesPoseHead(me_channels, ch[3], mlp=head_mlp)
        else:
            self.pose_head = PoseHead(me_channels, ch[3], mlp=head_mlp)
        self.confidence = PoseConfidence(cell=c.bev_cell, extent=c.bev_extent, min_height=c.bev_min_height)
        self.coarse_search = (
            BEVPoseSearch(cell=c.bev_cell, extent=c.bev_extent, max_shift=c.bev_max_shift,
                          yaw_range_deg=c.bev_yaw_range_deg, yaw_step_deg=c.bev_yaw_step_deg, yaw_origin=c.bev_yaw_origin,
                          min_height=c.bev_min_height, tilt=c.bev_tilt, far_shift=c.bev_far_shift,
                          far_cell=c.bev_far_cell, far_extent=c.bev_far_extent, retry_below=c.bev_retry_below,
                          far_candidates=c.bev_far_candidates, far_free_candidates=c.bev_far_free_candidates,
                          far_free_weight=c.bev_far_free_weight,
                          judge=self.confidence if c.bev_far_judge in ("confidence", "free_space") else None,
                          retry_confidence=c.bev_retry_confidence,
                          pick=(FreeSpaceCheck(cell=c.bev_cell, min_height=c.bev_min_height,
                                               extent=c.bev_extent if c.bev_free_space_extent is None
                                               else c.bev_free_space_extent,
                                               prior=c.bev_free_space_prior, both_ways=c.bev_free_space_both_ways,
                                               score=c.bev_free_space_score, free_weight=c.bev_free_space_weight)
                                if c.bev_far_judge == "free_space" else None), pick_below=c.bev_pick_below)
            if c.coarse_pose == "bev_search" else None
        )
        self.refiner = PWCPoseRefiner(
            (ch[0], ch[1], ch[2], me_channels), windows_target=c.refine_windows, k_target=c.refine_k_target,
            head_mlp=c.head_mlp, detach_pose=c.refine_detach_pose, residual=c.refine_residual,
            match_radius=c.refine_match_radius, match_tangent=c.refine_match_tangent, solver=c.refine_solver,
            robust_scale=c.refine_robust_scale, area_range=c.refine_area_range, planes=c.refine_planes,
            source_keep=c.refine_source_keep, max_step=c.refine_max_step, backend=c.ops_backend,
        )
        self.criterion = RegistrationLoss(alpha=c.loss_alpha, k_t_init=c.loss_k_t, k_r_init=c.loss_k_r,
                                          sign_invariant=c.loss_sign_invariant)

    # ------------------------------------------------------------------ inputs
    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    @torch.compiler.disable
    def project(self, clouds) -> RangeImage:
        """Points (a list of (N_i, 3+) tensors/arrays, or one cloud) -> a RangeImage on the model's device."""
        if isinstance(clouds, RangeImage):
            img = clouds
        else:
            if isinstance(clouds, (np.ndarray, Tensor)) and clouds.ndim == 2:
                clouds = [clouds]
            img = self.projection([c[:, :3] if isinstance(c, (np.ndarray, Tensor)) else c for c in clouds])
        return img.to(self.device)

    # ----------------------------------------------------------------- network
    def forward(self, source, target, *, return_attention: bool = False,
                init_pose: tuple[Tensor, Tensor] | None = None) -> RegistrationOutput:
        """Register a batch of pairs (see the class docstring).

        ``init_pose``: optional ``(q (B, 4), t (B, 3))`` that replaces the initial pose
        ``(q3, t3)`` of the head (a diagnostic: what the refiner makes of a given start).
        The BEV search (``coarse_pose="bev_search"``) reads every point of the clouds given,
        not only those the projection keeps.
        """
        src_img, tgt_img = self.project(source), self.project(target)
        if src_img.xyz.shape != tgt_img.xyz.shape:
            raise ValueError(f"source and target images differ: {tuple(src_img.xyz.shape)} vs {tuple(tgt_img.xyz.shape)}")
        points = None
        if self.coarse_search is not None and not isinstance(source, RangeImage) and not isinstance(target, RangeImage):
            one = lambda c: [c] if isinstance(c, (np.ndarray, Tensor)) and c.ndim == 2 else list(c)  # noqa: E731
            clouds = one(source)
            # both scans padded to one size: the search then reads them in one batch
            xyz, mask = pad_clouds(clouds + one(target), self.device)
            points = (xyz[:len(clouds)], mask[:len(clouds)], xyz[len(clouds):], mask[len(clouds):])
        return self.network(src_img.xyz, src_img.mask, tgt_img.xyz, tgt_img.mask,
                            src_img.row_elevation, tgt_img.row_elevation, return_attention=return_attention,
                            init_pose=init_pose, search_points=points)

    def network(self, src_xyz: Tensor, src_mask: Tensor, tgt_xyz: Tensor, tgt_mask: Tensor,
                src_row_elevation: Tensor | None = None, tgt_row_elevation: Tensor | None = None,
                *, return_attention: bool = False, init_pose: tuple[Tensor, Tensor] | None = None,
                search_points: tuple[Tensor, Tensor, Tensor, Tensor] | None = None) -> RegistrationOutput:
        """The network on range images: xyz (B, H, W, 3), masks (B, H, W), row elevations (B, H).

        ``search_points``: ``(src (B, N, 3), src_mask (B, N), tgt (B, M, 3), tgt_mask (B, M))``,
        the points the BEV search reads (None: the images' valid pixels).

        Tensors in, tensors out: this is what ``torch.compile`` and ``torch.export`` see.
        """
        B = src_xyz.shape[0]
        # 1. hierarchical feature extraction, one pass over both frames (shared weights)
        dtype = next(self.parameters()).dtype
        row_elev = None
        if src_row_elevation is not None and tgt_row_elevation is not None:
            row_elev = torch.cat([src_row_elevation, tgt_row_elevation])
        levels = self.backbone(torch.cat([src_xyz, tgt_xyz]).to(dtype), torch.cat([src_mask, tgt_mask]), row_elev)
        src, tgt = zip(*(_split(level, B) for level in levels))
        # 2. association on the coarsest level: motion embeddings FE
        s3, t3 = src[3], tgt[3]
        assoc = self.association(s3.feat, s3.xyz, s3.mask, t3.feat, t3.xyz, t3.mask)
        me = assoc.fe
        mask3, tmask3 = s3.mask.flatten(1), t3.mask.flatten(1)
        procrustes = isinstance(self.pose_head, ProcrustesPoseHead)
        # 3. feature-transformed optimal transport (RegFormer++): ME = FE ⊕ FE_trans ⊕ SF
        plan = None
        if self.feature_ot is not None:
            me = self.feature_ot(_flat(s3.xyz), _flat(assoc.src), _flat(t3.xyz), _flat(assoc.tgt), me,
                                 mask3, tmask3, return_transport=procrustes)
            if procrustes:
                me, plan = me
        elif procrustes:  # RegFormer: a transport plan of the associated features themselves
            plan = _feature_plan(_flat(assoc.src), _flat(assoc.tgt), mask3, tmask3, self.config)
        # 4. initial pose from ME and the level-3 source features (Eq. 13-15), or from the
        #    soft correspondences of the plan by a weighted Procrustes solve
        if procrustes:
            corr, mass = soft_correspondences(plan, _flat(t3.xyz))
            q3, t3_, logits = self.pose_head(me, _flat(s3.feat), mask3, _flat(s3.xyz), corr, mass,
                                             return_logits=True)
        else:
            q3, t3_, logits = self.pose_head(me, _flat(s3.feat), mask3, return_logits=True)
        if self.coarse_search is not None:  # the head's yaw corrected, the translation searched;
            # the head's own translation becomes a learned residual of the searched one
            pts = search_points or (_flat(src_xyz), src_mask.flatten(1), _flat(tgt_xyz), tgt_mask.flatten(1))
            q3, t_search, _ = self.coarse_search(*pts, q3)
            t3_ = t_search + t3_
        if init_pose is not None:
            q3, t3_ = (x.to(q3) for x in init_pose)
        h3, w3 = s3.mask.shape[1:]
        me_img = rearrange(me, "b (h w) c -> b h w c", h=h3, w=w3)
        logits_img = rearrange(logits, "b (h w) c -> b h w c", h=h3, w=w3)
        # 5. PWC refinement on levels 2, 1, 0 (Eq. 16-17)
        coarse = PyramidLevel(xyz=s3.xyz, feat=me_img, mask=s3.mask, row_elevation=s3.row_elevation)
        q_start, t_start = q3, t3_
        if self.training and max(self.config.refine_start_noise) > 0 and init_pose is None:
            q_start, t_start = _perturb(q3, t3_, *self.config.refine_start_noise)
        # in inference the levels finer than the output level are not computed
        stop = 0 if self.training else self.config.output_level
        dense = (tgt_xyz.to(dtype), tgt_mask) if self.config.refine_planes == "input" else None
        refined = self.refiner(list(src[:3]), list(tgt[:3]), coarse, q_start, t_start, coarse_logits=logits_img,
                               stop_level=stop, target_image=dense)
        poses = list(refined.poses)
        poses[3] = (q3, t3_)  # the level-3 loss sees the coarse pose itself
        transforms = [se3_from_qt(q, t) for q, t in poses]
        attention = None
        if return_attention:
            w = torch.softmax(logits.masked_fill(~mask3[..., None], float("-inf")), dim=1).nan_to_num(0.0)
            attention = w.mean(-1).reshape(B, h3, w3)
        transform = transforms[self.config.output_level]
        confidence = accepted = None
        if not (self.training or torch.compiler.is_compiling()):  # a score for the user (data-dependent: not traced)
            clouds = (_flat(src_xyz), src_mask.flatten(1), _flat(tgt_xyz), tgt_mask.flatten(1))
            margin = self.config.refine_fallback_margin
            if margin is None or self.config.output_level == 3:
                confidence = self.confidence(*clouds, transform)
            else:  # keep the coarse pose where the refined one lays clearly less structure onto the target
                tmap = self.confidence.target_map(*clouds[2:])  # one target map for both poses
                confidence = self.confidence(*clouds, transform, target_map=tmap)
                coarse_score = self.confidence(*clouds, transforms[3], above=confidence + margin, target_map=tmap)
                back = coarse_score > confidence + margin
                transform = torch.where(back[:, None, None], transforms[3], transform)
                confidence = torch.where(back, coarse_score, confidence)
            accepted = self.confidence.accept(confidence)
        return RegistrationOutput(transform=transform, poses=poses, transforms=transforms, attention=attention,
                                  confidence=confidence, accepted=accepted)

    # -------------------------------------------------------------- conveniences
    def loss(self, output: RegistrationOutput, T_gt: Tensor):
        """Multi-level loss (Sec. 3.8) against ground-truth (B, 4, 4) source->target poses."""
        q_gt, t_gt = se3_to_qt(T_gt.to(output.transform))
        return self.criterion(output.poses, q_gt, t_gt)

    def checkpoint_spec(self) -> ModelSpec:
        """What a checkpoint stores: the recipe's name and the complete config as its keyword
        arguments (so that the checkpoint does not depend on the recipe's defaults), and the
        modules that register a backbone or association of a user's own."""
        spec = model_spec(self)
        if spec is not None:
            name = spec.name
        else:
            from .checkpoint import recipe_of

            name = recipe_of(self.config)
        return ModelSpec(name, self.config.to_dict(), imports=part_modules(self.config))

    def export(self, source, target):
        """``torch.export`` the network for inference on one image size.

        Args:
            source, target: example inputs (anything :meth:`forward` takes) fixing the batch
                size and image size.

        Returns:
            A ``torch.export.ExportedProgram`` whose module takes
            ``(src_xyz, src_mask, tgt_xyz, tgt_mask, src_row_elevation, tgt_row_elevation)``
            (range images; project points with :meth:`project`) and returns the (B, 4, 4)
            transform. The custom ops appear as ``lidarreg::*`` nodes (registered through
            ``torch.library``); the projection itself is data-dependent preprocessing and
            stays outside.
        """
        src_img, tgt_img = self.project(source), self.project(target)
        args = (src_img.xyz, src_img.mask, tgt_img.xyz, tgt_img.mask, src_img.row_elevation, tgt_img.row_elevation)
        was_training = self.training
        self.eval()
        try:
            return torch.export.export(_TransformOnly(self), args)
        finally:
            self.train(was_training)

    def num_parameters(self) -> int:
        """Number of parameters (the loss's two learnable weights included)."""
        return sum(p.numel() for p in self.parameters())


class _TransformOnly(nn.Module):
    """Tensor-in, tensor-out view of a RegFormer for export."""

    def __init__(self, model: RegFormer) -> None:
        super().__init__()
        self.model = model

    def forward(self, src_xyz, src_mask, tgt_xyz, tgt_mask, src_row_elevation, tgt_row_elevation):
        return self.model.network(src_xyz, src_mask, tgt_xyz, tgt_mask, src_row_elevation, tgt_row_elevation).transform


def _feature_plan(src_feat: Tensor, tgt_feat: Tensor, src_mask: Tensor, tgt_mask: Tensor,
                  config: RegFormerConfig) -> Tensor:
    """(B, n, m) entropic transport plan on the cosine cost of two feature sets (uniform marginals
    over the valid points), for the Procrustes head of networks without FeatureOT."""
    f_s = torch.nn.functional.normalize(src_feat.float(), dim=-1, eps=1e-6)
    f_t = torch.nn.functional.normalize(tgt_feat.float(), dim=-1, eps=1e-6)
    cost = 1.0 - f_s @ f_t.transpose(1, 2)
    a = src_mask.float() / src_mask.sum(-1, keepdim=True).clamp_min(1)
    b = tgt_mask.float() / tgt_mask.sum(-1, keepdim=True).clamp_min(1)
    return log_sinkhorn(cost, a, b, config.ot_eps, config.ot_iters).exp()


def _split(level: PyramidLevel, B: int) -> tuple[PyramidLevel, PyramidLevel]:
    """A level computed on [source; target] -> (source level, target level)."""
    def part(sl: slice) -> PyramidLevel:
        re = level.row_elevation[sl] if level.row_elevation is not None else None
        return PyramidLevel(xyz=level.xyz[sl], feat=level.feat[sl], mask=level.mask[sl], row_elevation=re)

    return part(slice(0, B)), part(slice(B, 2 * B))


def _perturb(q: Tensor, t: Tensor, metres: float, degrees: float) -> tuple[Tensor, Tensor]:
    """``(q, t)`` (B, 4), (B, 3) moved by a random pose: uniform offsets of up to ``metres`` in x, y
    (a quarter in z) and rotations of up to ``degrees`` about z (a third about x, y), applied in
    the target frame; the offset is a constant, the gradient passes to ``q`` and ``t``."""
    B = q.shape[0]
    scale_t = q.new_tensor([metres, metres, 0.25 * metres])
    scale_r = q.new_tensor([degrees / 3, degrees / 3, degrees]) * (math.pi / 180)
    dt = (torch.rand(B, 3, dtype=q.dtype, device=q.device) * 2 - 1) * scale_t
    rv = (torch.rand(B, 3, dtype=q.dtype, device=q.device) * 2 - 1) * scale_r
    angle = rv.norm(dim=-1, keepdim=True)
    axis = rv / angle.clamp_min(1e-12)
    dq = torch.cat([torch.cos(0.5 * angle), axis * torch.sin(0.5 * angle)], -1)
    return compose_qt(dq, dt, q, t)
