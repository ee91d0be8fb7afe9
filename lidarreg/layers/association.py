"""Association modules by name: BAT and its cost-volume alternatives (RegFormer++ Table 11).

Every association takes ``dim`` (the channels of the coarsest level, set by the network) and
keyword settings (the paper's defaults), has the forward signature of
:class:`~lidarreg.layers.bat.BijectiveAssociation` and returns a
:class:`~lidarreg.layers.bat.BATOutput`, so a network swaps them by name. One registry
(:data:`ASSOCIATIONS`, a :class:`~lidarreg.models.registry.PartRegistry`) holds them: these
three, a user's own (``@register_association``) and those of installed packages (entry-point
group ``lidarreg.associations``).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from torch import nn

from ..models.registry import PartRegistry
from .bat import BijectiveAssociation
from .cost_volume import FlowEmbedding3DFlow, PWCLOCostVolume

__all__ = ["ASSOCIATIONS", "ASSOCIATION_ENTRY_POINT_GROUP", "create_association", "list_associations",
           "register_association"]

#: the entry-point group through which installed packages register associations
ASSOCIATION_ENTRY_POINT_GROUP = "lidarreg.associations"

#: every registered association: a read-only mapping name -> builder; each builder takes ``dim``
#: and keyword settings and has BijectiveAssociation's forward signature and output (:class:`BATOutput`)
ASSOCIATIONS = PartRegistry("association", ASSOCIATION_ENTRY_POINT_GROUP, fixed=("dim",))


def register_association(fn: Any = None, *, name: str | None = None) -> Any:
    """Register an association under its name (a decorator): ``@register_association`` (the
    class's or function's ``__name__``) or ``@register_association("name")``.

    The builder takes ``dim`` (the coarsest level's channels, passed by the network) and keyword
    settings (a recipe's ``association_kwargs``). A name registered again by another builder is
    an error.
    """
    return ASSOCIATIONS.register(fn, name=name)


def create_association(name: str, **settings: Any) -> nn.Module:
    """Build a registered association (``dim`` and its keyword settings).

    Raises:
        ValueError: an unknown name (the message lists the valid ones).
        TypeError: a non-string name, or a setting the association does not take (named).
    """
    return ASSOCIATIONS.create(name, **settings)


def list_associations(pattern: str | Iterable[str] | None = None) -> list[str]:
    """Registered association names, sorted; ``pattern``: shell-style wildcards."""
    return ASSOCIATIONS.names(pattern)


for _name, _builder in (("bat", BijectiveAssociation), ("pwclo_cost_volume", PWCLOCostVolume),
                        ("3dflow_cost_volume", FlowEmbedding3DFlow)):
    register_association(_builder, name=_name)
