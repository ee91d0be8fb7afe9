"""The backbones by name: ``@register_backbone``, :func:`create_backbone`, :func:`list_backbones`.

One registry (:data:`BACKBONES`, a :class:`~lidarreg.models.registry.PartRegistry`) holds every
backbone: the four of this package (RegFormer++ Table 10), those of a user's own module
(registered when it is imported) and those of installed packages, through the entry-point
group ``lidarreg.backbones``. A backbone is a class or a function that takes keyword
settings and returns a :class:`~lidarreg.backbones.base.Backbone`::

    import lidarreg

    @lidarreg.register_backbone                  # the function's name is the backbone's name
    def my_cnn(width=16):
        return MyCNN(width)                      # a lidarreg.backbones.Backbone

    backbone = lidarreg.create_backbone("my_cnn", width=8)
    lidarreg.list_backbones("my_*")              # ['my_cnn']

:func:`lidarreg.testing.check_backbone` checks that a backbone keeps the interface.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from ..models.registry import PartRegistry
from .base import Backbone
from .point_swin import PointSwinBackbone
from .point_transformer import PointTransformerBackbone
from .range_cnn import RangeCNNBackbone
from .set_abstraction import SetAbstractionBackbone

__all__ = ["BACKBONES", "BACKBONE_ENTRY_POINT_GROUP", "check_backbone_kwargs", "create_backbone", "list_backbones",
           "register_backbone"]

#: the entry-point group through which installed packages register backbones
BACKBONE_ENTRY_POINT_GROUP = "lidarreg.backbones"

#: every registered backbone: a read-only mapping name -> builder (class or function)
BACKBONES = PartRegistry("backbone", BACKBONE_ENTRY_POINT_GROUP)

def register_backbone(fn: Any = None, *, name: str | None = None) -> Any:
    """Register a backbone under its name (a decorator).

    Forms: ``@register_backbone`` (the class's or function's ``__name__`` is the name) and
    ``@register_backbone("name")``. The builder's keyword arguments are the backbone's settings
    (what ``create_backbone(name, **settings)`` and a recipe's ``backbone_kwargs`` pass); it
    returns a :class:`~lidarreg.backbones.base.Backbone`. A name registered again by another
    builder is an error.

    Returns:
        The builder, unchanged (bare form), or the decorator.
    """
    return BACKBONES.register(fn, name=name)


def create_backbone(name: str, **settings: Any) -> Backbone:
    """Build a registered backbone with keyword ``settings``.

    Raises:
        ValueError: an unknown name (the message lists the registered ones).
        TypeError: a setting the backbone does not take (named, with the backbone and its settings).
    """
    return BACKBONES.create(name, **settings)


def list_backbones(pattern: str | Iterable[str] | None = None) -> list[str]:
    """Registered backbone names, sorted; ``pattern``: shell-style wildcards (``"point_*"``)."""
    return BACKBONES.names(pattern)


def check_backbone_kwargs(name: str, **settings: Any) -> None:
    """Check settings of backbone ``name`` without building it (raises as :func:`create_backbone`)."""
    BACKBONES.check(name, settings)


for _name, _builder in (("point_swin", PointSwinBackbone), ("range_cnn", RangeCNNBackbone),
                        ("pointnet2", SetAbstractionBackbone), ("point_transformer", PointTransformerBackbone)):
    register_backbone(_builder, name=_name)
