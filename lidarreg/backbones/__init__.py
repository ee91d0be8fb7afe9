"""Feature-pyramid backbones with one interface (:class:`Backbone`), chosen by name.

RegFormer++ Table 10 swaps the Point Swin Transformer for other feature extractors;
:func:`create_backbone` builds any of them from its name.
"""

from __future__ import annotations

from typing import Callable

from .base import DEFAULT_STRIDES, Backbone, check_backbone_inputs, level_row_elevation
from .point_swin import PointSwinBackbone
from .point_transformer import PointTransformerBackbone
from .range_cnn import RangeCNNBackbone
from .set_abstraction import SetAbstractionBackbone

__all__ = [
    "BACKBONES",
    "Backbone",
    "DEFAULT_STRIDES",
    "PointSwinBackbone",
    "PointTransformerBackbone",
    "RangeCNNBackbone",
    "SetAbstractionBackbone",
    "check_backbone_inputs",
    "create_backbone",
    "level_row_elevation",
]

#: name -> backbone class; every class takes keyword hyper-parameters with paper defaults
BACKBONES: dict[str, Callable[..., Backbone]] = {
    "point_swin": PointSwinBackbone,
    "range_cnn": RangeCNNBackbone,
    "pointnet2": SetAbstractionBackbone,
    "point_transformer": PointTransformerBackbone,
}


def create_backbone(name: str, **kwargs) -> Backbone:
    """Build a backbone by name (``BACKBONES``); unknown names list the valid ones."""
    if name not in BACKBONES:
        raise ValueError(f"unknown backbone {name!r}; choose one of {', '.join(sorted(BACKBONES))}")
    return BACKBONES[name](**kwargs)
