"""Association modules by name: BAT and its cost-volume alternatives (RegFormer++ Table 11).

Every association takes ``dim`` (the channels of the coarsest level) and keyword
hyper-parameters (the paper's defaults), has the forward signature of
:class:`~lidarreg.layers.bat.BijectiveAssociation` and returns a
:class:`~lidarreg.layers.bat.BATOutput`, so a network swaps them by name.
"""

from __future__ import annotations

from collections.abc import Callable

from torch import nn

from .bat import BijectiveAssociation
from .cost_volume import FlowEmbedding3DFlow, PWCLOCostVolume

__all__ = ["ASSOCIATIONS", "create_association"]

#: name -> association module; each takes ``dim`` and keyword hyper-parameters (paper defaults)
#: and has BijectiveAssociation's forward signature and output (:class:`BATOutput`)
ASSOCIATIONS: dict[str, Callable[..., nn.Module]] = {
    "bat": BijectiveAssociation,
    "pwclo_cost_volume": PWCLOCostVolume,
    "3dflow_cost_volume": FlowEmbedding3DFlow,
}


def create_association(name: str, **kwargs) -> nn.Module:
    """Build an association module by name (:data:`ASSOCIATIONS`).

    Raises:
        ValueError: an unknown name (the message lists the valid ones).
        TypeError: a non-string name.
    """
    if not isinstance(name, str):
        raise TypeError(f"name must be a str, one of {', '.join(sorted(ASSOCIATIONS))}; got {type(name).__name__}")
    if name not in ASSOCIATIONS:
        raise ValueError(f"unknown association {name!r}; choose one of {', '.join(sorted(ASSOCIATIONS))}")
    return ASSOCIATIONS[name](**kwargs)
