"""Feature-pyramid backbones with one interface (:class:`Backbone`), registered by name.

RegFormer++ Table 10 swaps the Point Swin Transformer for other feature extractors; every
backbone, these and a user's own (``@register_backbone``), is built by
:func:`create_backbone` from its name and keyword settings (docs/backbones.md).
"""

from __future__ import annotations

from .base import DEFAULT_STRIDES, Backbone, check_backbone_inputs, level_row_elevation
from .point_swin import PointSwinBackbone
from .point_transformer import PointTransformerBackbone
from .range_cnn import RangeCNNBackbone
from .registry import (BACKBONE_ENTRY_POINT_GROUP, BACKBONES, check_backbone_kwargs, create_backbone, list_backbones,
                       register_backbone)
from .set_abstraction import SetAbstractionBackbone

__all__ = [
    "BACKBONES",
    "BACKBONE_ENTRY_POINT_GROUP",
    "Backbone",
    "DEFAULT_STRIDES",
    "PointSwinBackbone",
    "PointTransformerBackbone",
    "RangeCNNBackbone",
    "SetAbstractionBackbone",
    "check_backbone_inputs",
    "check_backbone_kwargs",
    "create_backbone",
    "level_row_elevation",
    "list_backbones",
    "register_backbone",
]
