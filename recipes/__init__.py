"""recipes: the published networks composed from the lidarreg layers.

RegFormer, RegFormer++ and every ablation of the paper's Tables 9-12 are registered
builders in the model registry of :mod:`lidarreg.models` (``recipes`` is loaded through the
``lidarreg.models`` entry point, so ``lidarreg train`` and the commands know them by name):

* ``recipes.create_model("regformer_pp_kitti", ot_iters=20)`` builds a network by name
  (keyword arguments: fields of :class:`RegFormerConfig`); ``pretrained=True`` loads the
  bundled weights of a model that has them; ``backbone="pointnet2"`` /
  ``backbone_kwargs={...}`` (and ``association`` / ``association_kwargs``) pick any part of
  the registries of :mod:`lidarreg` with its settings (:mod:`recipes.parts`);
* ``recipes.list_models("regformer_pp_*")`` lists names (shell wildcards),
  ``recipes.list_pretrained()`` the bundled weights;
* ``recipes.save_model(model, path)`` / ``recipes.load_model(path)`` write and read a
  checkpoint of any registered network;
* ``@recipes.register_model`` registers a network of your own (a builder function returning
  an ``nn.Module`` that follows the model protocol, ``docs/models.md``).
"""

from lidarreg.models import RegistrationOutput, register_model

from . import models  # noqa: F401  (registers the recipes)
from .checkpoint import CheckpointError, load_model, save_model
from .configs import RegFormerConfig
from .models import ABLATIONS
from .pretrained import PRETRAINED, load_pretrained, pretrained_card, pretrained_path
from .regformer_pp import RegFormer
from .registry import create_model, get_config, list_models, list_pretrained

__all__ = [
    "ABLATIONS",
    "CheckpointError",
    "PRETRAINED",
    "RegFormer",
    "RegFormerConfig",
    "RegistrationOutput",
    "create_model",
    "get_config",
    "list_models",
    "list_pretrained",
    "load_model",
    "load_pretrained",
    "pretrained_card",
    "pretrained_path",
    "register_model",
    "save_model",
]
