"""lidarreg: reusable PyTorch layers for learned LiDAR point-cloud registration.

The layers of RegFormer / RegFormer++ as independent modules that share the ops
of :mod:`lidarreg_ops`. Data flow (docs/conventions.md)::

    points ─RangeProjection─▶ RangeImage ─KernelPatchEmbedding─▶ PointSwinStage ×3
      ─BijectiveAssociation─▶ FE ─FeatureOT─▶ ME ─PoseHead─▶ (q3, t3)
      ─PWCPoseRefiner─▶ (q0, t0) ... ─RegistrationLoss

Subpackages: :mod:`lidarreg.io` (point files), :mod:`lidarreg.datasets`,
:mod:`lidarreg.geometry`, :mod:`lidarreg.pairs`, :mod:`lidarreg.augment`,
:mod:`lidarreg.refine`, :mod:`lidarreg.sim`.
"""

from . import geometry, io
from .association import AllToAllGathering, BATOutput, BijectiveAssociation
from .cost_volume import ASSOCIATIONS, FlowEmbedding3DFlow, PWCLOCostVolume, create_association
from .embedding import KernelPatchEmbedding
from .loss import RegistrationLoss, RegistrationLossOutput
from .masks import ProjectionMask, downsample_mask, mask_from_xyz, window_partition, window_reverse
from .optimal_transport import FeatureOT, log_sinkhorn
from .pose import PoseHead
from .procrustes import ProcrustesPoseHead, soft_correspondences, weighted_procrustes
from .projection import RangeProjection, RingRecoveryError, recover_rings, reproject
from .range_image import ProjectionStats, RangeImage
from .refinement import AttentiveCostVolume, PWCPoseRefiner, PyramidLevel, RefinerOutput, SetUpConv
from .sensors import SENSOR_PRESETS, Sensor, get_sensor, list_sensors
from .swin import PatchMerging, PointSwinBlock, PointSwinStage, WindowAttention

__version__ = "0.1.0"

__all__ = [
    "ASSOCIATIONS",
    "AllToAllGathering",
    "AttentiveCostVolume",
    "BATOutput",
    "BijectiveAssociation",
    "FeatureOT",
    "FlowEmbedding3DFlow",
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
    "SENSOR_PRESETS",
    "Sensor",
    "SetUpConv",
    "WindowAttention",
    "__version__",
    "create_association",
    "downsample_mask",
    "geometry",
    "get_sensor",
    "io",
    "list_sensors",
    "log_sinkhorn",
    "mask_from_xyz",
    "recover_rings",
    "reproject",
    "soft_correspondences",
    "weighted_procrustes",
    "window_partition",
    "window_reverse",
]
