"""lidarreg: reusable PyTorch layers for learned LiDAR point-cloud registration.

The layers of RegFormer / RegFormer++ as independent modules that share the ops of
:mod:`lidarreg_ops`, and everything around a registration network: the model protocol and
registry, data, training and evaluation. Data flow of RegFormer++ (docs/conventions.md)::

    points ─RangeProjection─▶ RangeImage ─KernelPatchEmbedding─▶ PointSwinStage ×3
      ─BijectiveAssociation─▶ FE ─FeatureOT─▶ ME ─PoseHead─▶ (q3, t3)
      ─PWCPoseRefiner─▶ (q0, t0) ... ─RegistrationLoss

The package is layered ``lidarreg_ops`` ← ``lidarreg`` ← ``recipes`` (the published
networks):

* :mod:`lidarreg.layers`: the network layers, one concept per module;
  :mod:`lidarreg.backbones`: feature-pyramid backbones built from them; backbones and
  associations are registered by name like networks (:func:`register_backbone`,
  :func:`create_backbone`, :func:`list_backbones`; :func:`register_association`, ...), and
  :func:`lidarreg.testing.check_backbone` checks that a backbone keeps the interface;
* :mod:`lidarreg.models`: the model protocol (:class:`RegistrationOutput`,
  :func:`register`), the registry (:func:`register_model`, :func:`create_model`) and
  checkpoints (:func:`save_model`, :func:`load_model`);
* :mod:`lidarreg.data`: point files, datasets, pair protocols, augmentation, the simulator;
* :mod:`lidarreg.train`: training; :mod:`lidarreg.evaluation`: metrics, the harness,
  odometry, classical baselines, ground-truth refinement, plots; :mod:`lidarreg.cli`: the
  ``lidarreg`` command;
* :mod:`lidarreg.geometry` (poses and quaternions) and :mod:`lidarreg.sensors` (sensor
  presets) are shared by all of them.

Importing ``lidarreg`` is cheap: the names below load their module on first use (so
``lidarreg --help`` does not import torch).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: public name -> the module that defines it (loaded on first access, PEP 562)
_EXPORTS: dict[str, str] = {
    # layers
    **dict.fromkeys(("ASSOCIATIONS", "create_association", "list_associations", "register_association"),
                    "lidarreg.layers.association"),
    **dict.fromkeys(("AllToAllGathering", "BATOutput", "BijectiveAssociation"), "lidarreg.layers.bat"),
    **dict.fromkeys(("BEVPoseSearch", "BEVSearchOutput", "bev_structure_map"), "lidarreg.layers.bev_search"),
    **dict.fromkeys(("GroundPlane", "ground_plane", "level_rotation"), "lidarreg.layers.ground"),
    **dict.fromkeys(("AttentiveCostVolume", "FlowEmbedding3DFlow", "PWCLOCostVolume"), "lidarreg.layers.cost_volume"),
    "KernelPatchEmbedding": "lidarreg.layers.embedding",
    **dict.fromkeys(("RegistrationLoss", "RegistrationLossOutput"), "lidarreg.layers.loss"),
    **dict.fromkeys(("ProjectionMask", "downsample_mask", "mask_from_xyz", "window_partition", "window_reverse"),
                    "lidarreg.layers.masks"),
    **dict.fromkeys(("FeatureOT", "log_sinkhorn"), "lidarreg.layers.optimal_transport"),
    "PoseHead": "lidarreg.layers.pose",
    **dict.fromkeys(("ProcrustesPoseHead", "soft_correspondences", "weighted_procrustes"), "lidarreg.layers.procrustes"),
    **dict.fromkeys(("RangeProjection", "RingRecoveryError", "recover_rings", "reproject"), "lidarreg.layers.projection"),
    "PyramidLevel": "lidarreg.layers.pyramid",
    **dict.fromkeys(("ProjectionStats", "RangeImage"), "lidarreg.layers.range_image"),
    **dict.fromkeys(("PWCPoseRefiner", "RefinerOutput", "SetUpConv"), "lidarreg.layers.refinement"),
    **dict.fromkeys(("PatchMerging", "PointSwinBlock", "PointSwinStage", "WindowAttention"), "lidarreg.layers.swin"),
    # backbones
    **dict.fromkeys(("create_backbone", "list_backbones", "register_backbone"), "lidarreg.backbones.registry"),
    # sensors
    **dict.fromkeys(("SENSOR_PRESETS", "Sensor", "get_sensor", "list_sensors"), "lidarreg.sensors"),
    # the model protocol, the registry, checkpoints
    **dict.fromkeys(("RegistrationModel", "RegistrationOutput", "register"), "lidarreg.models.protocol"),
    **dict.fromkeys(("create_model", "list_models", "list_pretrained", "register_model"), "lidarreg.models.registry"),
    **dict.fromkeys(("CheckpointError", "load_model", "save_model"), "lidarreg.models.checkpoint"),
}

#: subpackages and modules reachable as attributes (``lidarreg.geometry``), imported on first access
_SUBMODULES = frozenset({
    "backbones", "cli", "data", "evaluation", "geometry", "layers", "models", "sensors", "testing", "train",
})

__all__ = [
    "ASSOCIATIONS",
    "AllToAllGathering",
    "AttentiveCostVolume",
    "BATOutput",
    "BEVPoseSearch",
    "BEVSearchOutput",
    "BijectiveAssociation",
    "CheckpointError",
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
    "RegistrationModel",
    "RegistrationOutput",
    "RingRecoveryError",
    "SENSOR_PRESETS",
    "Sensor",
    "SetUpConv",
    "WindowAttention",
    "__version__",
    "bev_structure_map",
    "create_association",
    "create_backbone",
    "create_model",
    "downsample_mask",
    "geometry",
    "get_sensor",
    "ground_plane",
    "level_rotation",
    "list_associations",
    "list_backbones",
    "list_models",
    "list_pretrained",
    "list_sensors",
    "load_model",
    "log_sinkhorn",
    "mask_from_xyz",
    "recover_rings",
    "register",
    "register_association",
    "register_backbone",
    "register_model",
    "reproject",
    "save_model",
    "soft_correspondences",
    "weighted_procrustes",
    "window_partition",
    "window_reverse",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is not None:
        value = getattr(importlib.import_module(module), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__) | _SUBMODULES)


if TYPE_CHECKING:  # what static analysis (type checkers, the API reference) sees
    from . import geometry, io
    from .backbones.registry import create_backbone, list_backbones, register_backbone
    from .layers.association import ASSOCIATIONS, create_association, list_associations, register_association
    from .layers.bat import AllToAllGathering, BATOutput, BijectiveAssociation
    from .layers.bev_search import BEVPoseSearch, BEVSearchOutput, bev_structure_map
    from .layers.ground import GroundPlane, ground_plane, level_rotation
    from .layers.cost_volume import AttentiveCostVolume, FlowEmbedding3DFlow, PWCLOCostVolume
    from .layers.embedding import KernelPatchEmbedding
    from .layers.loss import RegistrationLoss, RegistrationLossOutput
    from .layers.masks import ProjectionMask, downsample_mask, mask_from_xyz, window_partition, window_reverse
    from .layers.optimal_transport import FeatureOT, log_sinkhorn
    from .layers.pose import PoseHead
    from .layers.procrustes import ProcrustesPoseHead, soft_correspondences, weighted_procrustes
    from .layers.projection import RangeProjection, RingRecoveryError, recover_rings, reproject
    from .layers.pyramid import PyramidLevel
    from .layers.range_image import ProjectionStats, RangeImage
    from .layers.refinement import PWCPoseRefiner, RefinerOutput, SetUpConv
    from .layers.swin import PatchMerging, PointSwinBlock, PointSwinStage, WindowAttention
    from .models.checkpoint import CheckpointError, load_model, save_model
    from .models.protocol import RegistrationModel, RegistrationOutput, register
    from .models.registry import create_model, list_models, list_pretrained, register_model
    from .sensors import SENSOR_PRESETS, Sensor, get_sensor, list_sensors
