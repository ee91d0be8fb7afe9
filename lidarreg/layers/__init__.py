"""``lidarreg.layers``: the network layers, one concept per module.

Data flow of RegFormer++ (docs/conventions.md)::

    points ─RangeProjection─▶ RangeImage ─KernelPatchEmbedding─▶ PointSwinStage ×3
      ─BijectiveAssociation─▶ FE ─FeatureOT─▶ ME ─PoseHead─▶ (q3, t3)
      ─PWCPoseRefiner─▶ (q0, t0) ... ─RegistrationLoss

========================  =====================================================================
module                    holds
========================  =====================================================================
``projection``            :class:`RangeProjection` (points to range images), ring recovery
``range_image``           the :class:`RangeImage` container
``masks``                 :class:`ProjectionMask`, validity and window attention masks
``embedding``             :class:`KernelPatchEmbedding`
``swin``                  the Point Swin Transformer blocks and stages, patch merging
``pyramid``               :class:`PyramidLevel`, the level of a feature pyramid
``bat``                   the Bijective Association Transformer and all-to-all gathering
``cost_volume``           the refiner's attentive cost volume and the cost-volume associations
``association``           every association (BAT, cost volumes) by name
``optimal_transport``     :class:`FeatureOT` and the log-domain Sinkhorn
``pose``                  :class:`PoseHead` (pose regression)
``procrustes``            :class:`ProcrustesPoseHead` (pose from soft correspondences)
``bev_search``            :class:`BEVPoseSearch` (coarse pose from BEV structure and the ground)
``confidence``            ``PoseConfidence`` (a score of every pose: the structure it lays, its rivals)
``free_space``            ``FreeSpaceCheck`` (candidate poses against the target's seen free space)
``ground``                :func:`ground_plane` (a scan's ground plane), :func:`level_rotation`
``refinement``            :class:`PWCPoseRefiner` and its set upconv
``loss``                  :class:`RegistrationLoss`
``checks``                the input checks the layers share
``helpers``               masked softmax, the shared MLP, masking / flattening helpers
========================  =====================================================================

Every name below is also exported by :mod:`lidarreg` itself (``lidarreg.PoseHead``).
"""

from .association import ASSOCIATIONS, create_association, list_associations, register_association
from .bev_search import BEVPoseSearch, BEVSearchOutput, bev_structure_map
from .bat import AllToAllGathering, BATOutput, BijectiveAssociation
from .cost_volume import AttentiveCostVolume, FlowEmbedding3DFlow, PWCLOCostVolume
from .embedding import KernelPatchEmbedding
from .ground import GroundPlane, ground_plane, level_rotation
from .loss import RegistrationLoss, RegistrationLossOutput
from .masks import ProjectionMask, downsample_mask, mask_from_xyz, window_partition, window_reverse
from .optimal_transport import FeatureOT, log_sinkhorn
from .pose import PoseHead
from .procrustes import ProcrustesPoseHead, soft_correspondences, weighted_procrustes
from .projection import RangeProjection, RingRecoveryError, recover_rings, reproject
from .pyramid import PyramidLevel
from .range_image import ProjectionStats, RangeImage
from .refinement import PWCPoseRefiner, RefinerOutput, SetUpConv
from .swin import PatchMerging, PointSwinBlock, PointSwinStage, WindowAttention

__all__ = [
    "ASSOCIATIONS",
    "AllToAllGathering",
    "AttentiveCostVolume",
    "BATOutput",
    "BEVPoseSearch",
    "BEVSearchOutput",
    "BijectiveAssociation",
    "FeatureOT",
    "FlowEmbedding3DFlow",
    "GroundPlane",
    "KernelPatchEmbedding",
    "PWCLOCostVolume",
    "PWCPoseRefiner",
    "PatchMerging",
    "PointSwinBlock",
    "PointSwinStage",
    "PoseHead",
    "ProcrustesPoseHead",
    "ProjectionMask",
    "ProjectionStats",
    "PyramidLevel",
    "RangeImage",
    "RangeProjection",
    "RefinerOutput",
    "RegistrationLoss",
    "RegistrationLossOutput",
    "RingRecoveryError",
    "SetUpConv",
    "WindowAttention",
    "bev_structure_map",
    "create_association",
    "downsample_mask",
    "ground_plane",
    "level_rotation",
    "list_associations",
    "log_sinkhorn",
    "mask_from_xyz",
    "recover_rings",
    "register_association",
    "reproject",
    "soft_correspondences",
    "weighted_procrustes",
    "window_partition",
    "window_reverse",
]
