"""The published networks and the paper's ablation variants, each a registered config.

RegFormer (ICCV 2023) is RegFormer++ without the feature-transformed optimal transport:
its pose head regresses the pose directly from the motion embedding FE (Sec. 1, 3.6).
Everything else -- projection, kernel patch embedding, Point Swin Transformer, BAT,
PWC refinement, loss -- is shared (the RegFormer++ paper adds the OT module and details
of the CUDA patch embedding and network settings, which RegFormer already used).

Every recipe is a registered builder (:func:`recipes.registry.regformer_recipe`):
``recipes.create_model("regformer_pp_kitti", ot_iters=20)`` builds
``RegFormer(config.override(ot_iters=20))``, and ``recipes.models.regformer_pp_kitti(...)``
is the same function.
"""

from __future__ import annotations

from .configs import RegFormerConfig
from .registry import regformer_recipe

__all__: list[str] = []


def _base(sensor: str, feature_ot: bool, description: str) -> RegFormerConfig:
    return RegFormerConfig(sensor=sensor, feature_ot=feature_ot, description=description)


# ----------------------------------------------------------------- the networks
@regformer_recipe(paper_ref="RegFormer++, KITTI (Table 3)")
def regformer_pp_kitti() -> RegFormerConfig:
    return _base("hdl64", True, "RegFormer++ for KITTI HDL-64E scans, 64x1792")


@regformer_recipe(paper_ref="RegFormer (ICCV 2023), KITTI")
def regformer_kitti() -> RegFormerConfig:
    return _base("hdl64", False, "RegFormer for KITTI HDL-64E scans, 64x1792 (no FeatureOT)")


@regformer_recipe(paper_ref="RegFormer++, nuScenes (Table 4)")
def regformer_pp_nuscenes() -> RegFormerConfig:
    return _base("hdl32", True, "RegFormer++ for nuScenes HDL-32E scans, 32x1792")


@regformer_recipe(paper_ref="RegFormer (ICCV 2023), nuScenes")
def regformer_nuscenes() -> RegFormerConfig:
    return _base("hdl32", False, "RegFormer for nuScenes HDL-32E scans, 32x1792 (no FeatureOT)")


@regformer_recipe(paper_ref="RegFormer++, Argoverse (Table 6)")
def regformer_pp_argoverse() -> RegFormerConfig:
    return _base("av2", True, "RegFormer++ for Argoverse 2 (two stacked VLP-32C, 64x1792, up_lidar frame)")


# ------------------------------------- the deviations from the paper: variants of the networks
def _variant(name: str, base, description: str, paper_ref: str, **changes) -> None:
    def make() -> RegFormerConfig:
        return base.make_config().override(description=description, **changes)

    regformer_recipe(make, name=name, paper_ref=paper_ref)


_KABSCH = "not in the paper: initial pose by weighted Procrustes (docs/procrustes.md)"
_BEV = "not in the paper: coarse yaw and translation by BEV structure search (docs/bev_search.md)"
_BEV_MATCH = ("not in the paper: coarse pose by BEV structure search (docs/bev_search.md), refined by weighted "
              "Procrustes on the cost volumes' learned correspondences (docs/refinement.md)")
_BEV_PLANES = ("not in the paper: coarse pose by BEV structure search (docs/bev_search.md), refined by point-to-plane "
               "steps on the cost volumes' learned correspondences, planes from the dense target, robust weights "
               "(docs/refinement.md)")

#: the networks with a coarse pose that is not the paper's:
#: (name, base, description, reference, config changes)
VARIANTS = [
    ("regformer_pp_kitti_kabsch", regformer_pp_kitti, "RegFormer++ for KITTI, initial pose by weighted Procrustes",
     _KABSCH, dict(pose_head="procrustes")),
    ("regformer_kitti_kabsch", regformer_kitti, "RegFormer for KITTI, initial pose by weighted Procrustes",
     _KABSCH, dict(pose_head="procrustes")),
    ("regformer_pp_nuscenes_kabsch", regformer_pp_nuscenes,
     "RegFormer++ for nuScenes, initial pose by weighted Procrustes", _KABSCH, dict(pose_head="procrustes")),
    ("regformer_pp_kitti_bev", regformer_pp_kitti,
     "RegFormer++ for KITTI, coarse yaw and translation by BEV structure search", _BEV, dict(coarse_pose="bev_search")),
    ("regformer_pp_kitti_bev_procrustes", regformer_pp_kitti,
     "RegFormer++ for KITTI, coarse pose by BEV structure search, refined by learned correspondences", _BEV_MATCH,
     dict(coarse_pose="bev_search", refine_residual="procrustes")),
    ("regformer_pp_kitti_bev_planes", regformer_pp_kitti,
     "RegFormer++ for KITTI, coarse pose by BEV structure search, refined by point-to-plane steps on learned "
     "correspondences", _BEV_PLANES,
     dict(coarse_pose="bev_search", refine_residual="procrustes", refine_solver="point_to_plane",
          refine_planes="input", refine_robust_scale=(0.15, 0.3, 0.6), refine_area_range=(5.0, 5.0, 5.0),
          bev_far_judge="free_space", bev_pick_below=0.25, bev_free_space_prior=10.0, bev_free_space_both_ways=True,
          bev_free_space_extent=60.0, bev_far_free_candidates=1, bev_free_space_score="margin",
          bev_free_space_weight=0.5, bev_retry_confidence=0.3,
          bev_far_candidates=24, bev_far_cell=1.0, refine_fallback_margin=0.05, refine_max_step=(1.0, 2.0),
          refine_match_radius=(0.5, 1.0, 2.0), refine_match_tangent=0.05,
          refine_source_keep=(2, 2, 1), refine_k_target=(2, 3, 3), refine_windows=((9, 31), (7, 25), (5, 15)))),
    ("regformer_kitti_bev", regformer_kitti,
     "RegFormer for KITTI, coarse yaw and translation by BEV structure search", _BEV, dict(coarse_pose="bev_search")),
    ("regformer_pp_nuscenes_bev", regformer_pp_nuscenes,
     "RegFormer++ for nuScenes, coarse yaw and translation by BEV structure search", _BEV,
     dict(coarse_pose="bev_search")),
]
for _name, _builder, _desc, _ref, _changes in VARIANTS:
    _variant(_name, _builder, _desc, _ref, **_changes)


# ------------------------------------------------------------------ ablations
def _ablation(name: str, ref: str, description: str, **changes) -> None:
    def make() -> RegFormerConfig:
        return regformer_pp_kitti.make_config().override(description=description, **changes)

    regformer_recipe(make, name=name, paper_ref=ref)


#: every ablation of Tables 9-12: (recipe name, table row, description, config changes)
ABLATIONS: list[tuple[str, str, str, dict]] = [
    # Table 9: the pose of each level of the hierarchy
    ("regformer_pp_kitti_level3", "Table 9 (a)", "output the initial pose q3, t3", dict(output_level=3)),
    ("regformer_pp_kitti_level2", "Table 9 (b)", "output the pose of level 2", dict(output_level=2)),
    ("regformer_pp_kitti_level1", "Table 9 (c)", "output the pose of level 1", dict(output_level=1)),
    # Table 10: the Point Swin Transformer
    ("regformer_pp_kitti_no_mask", "Table 10 (a)", "without the projection mask", dict(use_mask=False)),
    ("regformer_pp_kitti_cnn_backbone", "Table 10 (b)", "backbone replaced by a 2D CNN", dict(backbone="range_cnn")),
    ("regformer_pp_kitti_pointnet2_backbone", "Table 10 (c)", "backbone replaced by PointNet++",
     dict(backbone="pointnet2")),
    ("regformer_pp_kitti_point_transformer_backbone", "Table 10 (d)", "backbone replaced by Point Transformer",
     dict(backbone="point_transformer")),
    # Table 11: the Bijective Association Transformer
    ("regformer_pp_kitti_no_cross_attention", "Table 11 (a)", "BAT without cross attention",
     dict(use_cross_attention=False)),
    ("regformer_pp_kitti_no_all_to_all", "Table 11 (b)", "BAT gathering only the 16 nearest targets",
     dict(all_to_all_k=16)),
    ("regformer_pp_kitti_pwclo_cost_volume", "Table 11 (c)", "BAT replaced by the PWCLO-Net cost volume",
     dict(association="pwclo_cost_volume")),
    ("regformer_pp_kitti_3dflow_cost_volume", "Table 11 (d)", "BAT replaced by the 3DFlow cost volume",
     dict(association="3dflow_cost_volume")),
    # Table 12: the transformed features of the optimal transport
    ("regformer_pp_kitti_no_ot", "Table 12 row 1", "no SF, no FE_trans (ME = FE)", dict(feature_ot=False)),
    ("regformer_pp_kitti_ot_sf_only", "Table 12 row 2", "OT with SF only", dict(ot_fe_trans=False)),
    ("regformer_pp_kitti_ot_fe_trans_only", "Table 12 row 3", "OT with FE_trans only", dict(ot_sf=False)),
]

for _name, _ref, _desc, _changes in ABLATIONS:
    _ablation(_name, _ref, _desc, **_changes)
