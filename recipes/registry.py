"""The recipes in the model registry of :mod:`lidarreg.models`.

``register_model``, ``create_model``, ``list_models``, ``list_pretrained``, ``save_model`` and
``load_model`` are those of :mod:`lidarreg.models` (one registry for every network, the
recipes' and anyone else's). This module adds what is particular to the RegFormer family:
:func:`regformer_recipe` registers a RegFormer builder for a config function, and
:func:`get_config` gives the :class:`~recipes.configs.RegFormerConfig` of a recipe without
building the network.
"""

from __future__ import annotations

from typing import Any, Callable

from lidarreg.models.registry import ModelEntry, create_model, list_models, list_pretrained, model_entry, register_model

from .configs import RegFormerConfig

__all__ = ["ModelEntry", "create_model", "get_config", "list_models", "list_pretrained", "regformer_recipe",
           "register_model"]


def regformer_recipe(make_config: Callable[[], RegFormerConfig] | None = None, *, name: str | None = None,
                     paper_ref: str = "") -> Any:
    """Register the RegFormer builder of a config function (a decorator).

    The registered builder is ``name(**overrides) -> RegFormer(make_config().override(**overrides))``:
    its keyword arguments are fields of :class:`~recipes.configs.RegFormerConfig` (unknown keys
    raise ``TypeError`` listing the valid ones). ``name`` defaults to the function's name.

    Returns:
        The builder (``recipes.models.regformer_pp_kitti(ot_iters=20)`` builds a network).
    """
    def deco(fn: Callable[[], RegFormerConfig]) -> Callable[..., Any]:
        model_name = name or fn.__name__

        def config(**overrides: Any) -> RegFormerConfig:
            return fn().override(**overrides)

        def builder(**overrides: Any):
            from .regformer_pp import RegFormer

            return RegFormer(config(**overrides))

        builder.__name__ = builder.__qualname__ = model_name
        builder.__module__ = fn.__module__
        builder.__doc__ = f"{fn().description or model_name}: ``RegFormer(config.override(**overrides))``."
        builder.make_config = fn  # type: ignore[attr-defined]
        register_model(model_name, paper_ref, description=fn().description, config=config)(builder)
        return builder

    return deco(make_config) if make_config is not None else deco


def get_config(name: str, **overrides: Any) -> RegFormerConfig:
    """The :class:`~recipes.configs.RegFormerConfig` of recipe ``name`` with checked overrides.

    Raises:
        ValueError: an unknown model, or a registered model that is not a RegFormer recipe.
        TypeError: unknown keys (listing the valid ones) or values of the wrong type.
    """
    entry = model_entry(name)
    config = entry.config(**overrides) if entry.config is not None else None
    if not isinstance(config, RegFormerConfig):
        raise ValueError(f"model {name!r} is not a RegFormer recipe (it has no RegFormerConfig)")
    return config
