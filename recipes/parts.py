"""The swappable parts of a RegFormer network, each built by name from the config.

Small registries (RegFormer++ Tables 10-11): a backbone produces the feature pyramid,
an association produces the motion embedding FE at the coarsest level. Adding a part is
one entry here; the network code does not change.
"""

from __future__ import annotations

from typing import Callable

from torch import nn

from lidarreg.layers import AllToAllGathering, BijectiveAssociation
from lidarreg.backbones import Backbone, create_backbone

from .configs import RegFormerConfig

__all__ = ["ASSOCIATION_BUILDERS", "BACKBONE_BUILDERS", "build_association", "build_backbone"]


def _point_swin(cfg: RegFormerConfig) -> Backbone:
    return create_backbone(
        "point_swin", embed_kernel=cfg.embed_kernel, embed_k=cfg.embed_k, embed_max_dist=cfg.embed_max_dist,
        embed_mlp=cfg.embed_mlp, depths=cfg.depths, heads=cfg.heads, window_size=cfg.window_size,
        mlp_ratio=cfg.mlp_ratio, drop_path=cfg.drop_path, use_mask=cfg.use_mask, coarse_pool=cfg.coarse_pool,
        backend=cfg.ops_backend,
    )


def _by_name(name: str) -> Callable[[RegFormerConfig], Backbone]:
    return lambda cfg: create_backbone(name)


#: backbone name -> builder(config)
BACKBONE_BUILDERS: dict[str, Callable[[RegFormerConfig], Backbone]] = {
    "point_swin": _point_swin,
    "range_cnn": _by_name("range_cnn"),
    "pointnet2": _by_name("pointnet2"),
    "point_transformer": _by_name("point_transformer"),
}


def _bat(cfg: RegFormerConfig, dim: int) -> nn.Module:
    gather = AllToAllGathering(in_dim=dim, neighbor_k=cfg.neighbor_k, k=cfg.all_to_all_k)
    return BijectiveAssociation(
        dim=dim, num_heads=cfg.bat_heads, depth=cfg.bat_depth, window_size=cfg.window_size,
        mlp_ratio=cfg.mlp_ratio, drop_path=cfg.drop_path, gather=gather,
        use_cross_attention=cfg.use_cross_attention, use_mask=cfg.use_mask,
    )


def _cost_volume(name: str) -> Callable[[RegFormerConfig, int], nn.Module]:
    def build(cfg: RegFormerConfig, dim: int) -> nn.Module:
        from lidarreg.layers.association import create_association

        return create_association(name, dim=dim)

    return build


#: association name -> builder(config, channels of the coarsest level)
ASSOCIATION_BUILDERS: dict[str, Callable[[RegFormerConfig, int], nn.Module]] = {
    "bat": _bat,
    "pwclo_cost_volume": _cost_volume("pwclo_cost_volume"),
    "3dflow_cost_volume": _cost_volume("3dflow_cost_volume"),
}


def _pick(kind: str, table: dict, name: str):
    if name not in table:
        raise ValueError(f"unknown {kind} {name!r}; choose one of {', '.join(sorted(table))}")
    return table[name]


def build_backbone(cfg: RegFormerConfig) -> Backbone:
    """The backbone named by ``cfg.backbone``."""
    return _pick("backbone", BACKBONE_BUILDERS, cfg.backbone)(cfg)


def build_association(cfg: RegFormerConfig, dim: int) -> nn.Module:
    """The association named by ``cfg.association`` on ``dim``-channel coarse features."""
    return _pick("association", ASSOCIATION_BUILDERS, cfg.association)(cfg, dim)
