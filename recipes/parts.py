"""The swappable parts of a RegFormer network, built by name from the config.

A backbone produces the feature pyramid, an association the motion embedding FE at the
coarsest level (RegFormer++ Tables 10-11). Both come from the registries of :mod:`lidarreg`
(:data:`lidarreg.backbones.BACKBONES`, :data:`lidarreg.layers.association.ASSOCIATIONS`):
``backbone="name"`` picks any registered backbone and ``backbone_kwargs`` are its settings,
likewise ``association`` / ``association_kwargs``.

The paper's parts take their settings from fields of the config: the Point Swin backbone
from :data:`POINT_SWIN_FIELDS` (plus ``window_size``, ``mlp_ratio``, ``drop_path``,
``use_mask``, ``ops_backend``), BAT from :data:`BAT_FIELDS` (plus ``window_size``,
``mlp_ratio``, ``drop_path``, ``use_mask``). A field of those lists that differs from its
default while another part is chosen would be ignored, so it is an error that names it and
the part; so is a setting in ``backbone_kwargs`` / ``association_kwargs`` that the part's
builder does not take.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from torch import nn

    from lidarreg.backbones import Backbone

    from .configs import RegFormerConfig

__all__ = ["BAT_FIELDS", "POINT_SWIN_FIELDS", "association_channels", "association_settings", "backbone_settings", "build_association",
           "build_backbone", "check_parts", "part_modules"]

#: fields of RegFormerConfig that are settings of the ``point_swin`` backbone alone
POINT_SWIN_FIELDS = ("embed_kernel", "embed_k", "embed_max_dist", "embed_mlp", "depths", "heads", "coarse_grid")
#: fields of RegFormerConfig that are settings of the ``bat`` association alone
BAT_FIELDS = ("bat_depth", "bat_heads", "use_cross_attention", "all_to_all_k", "neighbor_k")


def _changed(cfg: RegFormerConfig, names: tuple[str, ...]) -> list[str]:
    defaults = {f.name: f.default for f in dataclasses.fields(cfg)}
    return [n for n in names if getattr(cfg, n) != defaults[n]]


def _field_clash(kind: str, key: str, kwargs: dict[str, Any], fields: dict[str, str]) -> None:
    clash = sorted(k for k in kwargs if k in fields)
    if clash:
        raise TypeError(f"{key}: {', '.join(clash)} of the {kind} come from the config "
                        f"({', '.join(f'{k} <- {fields[k]}' for k in clash)}); set the field, not {key}")


def backbone_settings(cfg: RegFormerConfig) -> dict[str, Any]:
    """The keyword settings the config passes to its backbone's builder (checked).

    Raises:
        ValueError: an unknown backbone.
        TypeError: a setting the backbone does not take, or a Point Swin field changed for
            another backbone (both named, with the backbone).
    """
    from lidarreg.backbones import BACKBONES

    kwargs = dict(cfg.backbone_kwargs)
    entry = BACKBONES.entry(cfg.backbone)
    if cfg.backbone == "point_swin":
        from_fields = {**{n: n for n in POINT_SWIN_FIELDS if n != "coarse_grid"},
                       "window_size": "window_size", "mlp_ratio": "mlp_ratio", "drop_path": "drop_path",
                       "use_mask": "use_mask", "coarse_pool": "coarse_grid", "backend": "ops_backend"}
        _field_clash("point_swin backbone", "backbone_kwargs", kwargs, from_fields)
        base = {k: (cfg.coarse_pool if k == "coarse_pool" else getattr(cfg, v)) for k, v in from_fields.items()}
        kwargs = {**base, **kwargs}
    else:
        changed = _changed(cfg, POINT_SWIN_FIELDS)
        if changed:
            takes = [n for n in changed if entry.takes(n)]
            hint = (f"pass {cfg.backbone}'s own in backbone_kwargs (e.g. backbone_kwargs={{{takes[0]!r}: ...}})"
                    if takes else f"{cfg.backbone}'s settings: {', '.join(entry.settings()) or 'none'}")
            raise TypeError(f"backbone {cfg.backbone!r} does not take {', '.join(changed)}: "
                            f"{'those are settings' if len(changed) > 1 else 'that is a setting'} of the point_swin "
                            f"backbone (fields of RegFormerConfig); {hint}")
        if cfg.ops_backend is not None and "backend" not in kwargs and entry.takes("backend"):
            kwargs["backend"] = cfg.ops_backend
    BACKBONES.check(cfg.backbone, kwargs)
    return kwargs


def association_settings(cfg: RegFormerConfig) -> dict[str, Any]:
    """The keyword settings (besides ``dim``) the config passes to its association (checked).

    For BAT, ``gather`` is an :class:`~lidarreg.AllToAllGathering` built from ``neighbor_k`` and
    ``all_to_all_k`` when the association is built; here it stands as ``None``.

    Raises:
        ValueError: an unknown association.
        TypeError: a setting the association does not take, or a BAT field changed for another
            association (both named, with the association).
    """
    from lidarreg.layers.association import ASSOCIATIONS

    kwargs = dict(cfg.association_kwargs)
    ASSOCIATIONS.entry(cfg.association)
    if cfg.association == "bat":
        from_fields = {"num_heads": "bat_heads", "depth": "bat_depth", "window_size": "window_size",
                       "mlp_ratio": "mlp_ratio", "drop_path": "drop_path", "gather": "neighbor_k, all_to_all_k",
                       "use_cross_attention": "use_cross_attention", "use_mask": "use_mask"}
        _field_clash("bat association", "association_kwargs", kwargs, from_fields)
        base = {k: (None if k == "gather" else getattr(cfg, v)) for k, v in from_fields.items()}
        kwargs = {**base, **kwargs}
    else:
        changed = _changed(cfg, BAT_FIELDS)
        if changed:
            raise TypeError(f"association {cfg.association!r} does not take {', '.join(changed)}: "
                            f"{'those are settings' if len(changed) > 1 else 'that is a setting'} of the bat "
                            f"association (fields of RegFormerConfig); pass {cfg.association}'s own in "
                            "association_kwargs")
    ASSOCIATIONS.check(cfg.association, kwargs)
    return kwargs


def check_parts(cfg: RegFormerConfig) -> None:
    """Check the config's backbone and association and their settings without building them."""
    backbone_settings(cfg)
    association_settings(cfg)


def build_backbone(cfg: RegFormerConfig) -> Backbone:
    """The backbone named by ``cfg.backbone`` with its settings."""
    from lidarreg.backbones import create_backbone

    return create_backbone(cfg.backbone, **backbone_settings(cfg))


def build_association(cfg: RegFormerConfig, dim: int) -> nn.Module:
    """The association named by ``cfg.association`` on ``dim``-channel coarse features."""
    from lidarreg.layers import AllToAllGathering
    from lidarreg.layers.association import create_association

    kwargs = association_settings(cfg)
    if cfg.association == "bat" and kwargs.get("gather") is None:
        kwargs["gather"] = AllToAllGathering(in_dim=dim, neighbor_k=cfg.neighbor_k, k=cfg.all_to_all_k)
    return create_association(cfg.association, dim=dim, **kwargs)


def part_modules(cfg: RegFormerConfig) -> tuple[str, ...]:
    """The modules, outside lidarreg, that register the config's backbone and association (a
    checkpoint records them, so that loading it imports them before the network is rebuilt)."""
    from lidarreg.backbones import BACKBONES
    from lidarreg.layers.association import ASSOCIATIONS

    out = []
    for registry, name in ((BACKBONES, cfg.backbone), (ASSOCIATIONS, cfg.association)):
        module = registry.entry(name).module
        if (module and not module.startswith("__") and module.split(".")[0] not in ("lidarreg", "recipes")
                and module not in out):
            out.append(module)
    return tuple(out)


def association_channels(association: nn.Module, dim: int) -> int:
    """The width of the motion embedding FE an association returns: its ``out_channels`` or
    ``out_dim``, else its gathering's (BAT's :class:`~lidarreg.AllToAllGathering`), else ``dim``."""
    for part in (association, getattr(association, "gather", None)):
        for attr in ("out_channels", "out_dim"):
            value = getattr(part, attr, None)
            if isinstance(value, int) and not isinstance(value, bool):
                return value
    return dim
