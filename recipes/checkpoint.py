"""Checkpoints of the recipes: those of :mod:`lidarreg.models.checkpoint`, and the reader of the
older RegFormer format.

A recipe's checkpoint is an ordinary model checkpoint (``lidarreg.save_model``): the recipe's
name and, as its keyword arguments, the complete :class:`~recipes.configs.RegFormerConfig`.
Checkpoints written by earlier versions (format ``lidarreg-regformer-1``: the config alone,
no name) load too: :func:`recipe_of` names the recipe the config comes from.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from typing import Any

from lidarreg.models.checkpoint import CheckpointError, load_model, register_checkpoint_format, save_model

from .configs import RegFormerConfig

__all__ = ["LEGACY_FORMAT", "CheckpointError", "load_model", "recipe_of", "save_model"]

#: the format of the checkpoints of earlier versions (a RegFormerConfig in the header, no model name)
LEGACY_FORMAT = "lidarreg-regformer-1"


def recipe_of(config: RegFormerConfig) -> str:
    """The recipe a config comes from: the one with the same description, or else the one whose
    config differs from it in the fewest fields (its overrides)."""
    from lidarreg.models.registry import list_models, model_entry

    best, best_diff = "regformer_pp_kitti", None
    for name in list_models():
        entry = model_entry(name)
        if entry.config is None:
            continue
        base = entry.config()
        if not isinstance(base, RegFormerConfig):
            continue
        if base.description and base.description == config.description:
            return name
        diff = sum(getattr(base, f.name) != getattr(config, f.name) for f in dataclasses.fields(config)
                   if f.name != "description")
        if best_diff is None or diff < best_diff:
            best, best_diff = name, diff
    return best


def _read_legacy(meta: Mapping[str, str]) -> tuple[str, dict[str, Any]]:
    config = RegFormerConfig.from_dict(json.loads(meta["config"]))
    return recipe_of(config), config.to_dict()


register_checkpoint_format(LEGACY_FORMAT, _read_legacy)
