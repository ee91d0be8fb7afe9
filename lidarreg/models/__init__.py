"""``lidarreg.models``: the model protocol, the registry of networks, and checkpoints.

* :mod:`~lidarreg.models.protocol`: what a registration network does
  (``forward(source, target) -> RegistrationOutput``, ``loss(output, T_gt)``), and
  :func:`register`, which registers one pair with any such network;
* :mod:`~lidarreg.models.registry`: networks by name (:func:`register_model`,
  :func:`create_model`, :func:`list_models`), pretrained weights by name, the
  ``lidarreg.models`` entry points of installed packages, and :class:`PartRegistry`, the
  registry of a network's parts (backbones, associations);
* :mod:`~lidarreg.models.checkpoint`: :func:`save_model` / :func:`load_model` for any
  registered network.

See ``docs/models.md``.
"""

from .checkpoint import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    CheckpointInfo,
    checkpoint_info,
    load_model,
    register_checkpoint_format,
    save_model,
)
from .protocol import RegistrationModel, RegistrationOutput, loss_total, model_device, model_sensor, register
from .registry import (
    ENTRY_POINT_GROUP,
    ModelEntry,
    ModelSpec,
    PartEntry,
    PartRegistry,
    PretrainedEntry,
    check_model_kwargs,
    create_model,
    default_pretrained,
    import_models,
    is_model,
    list_models,
    list_pretrained,
    load_plugins,
    load_pretrained,
    model_entry,
    model_spec,
    pretrained_card,
    pretrained_entry,
    pretrained_path,
    register_model,
    register_pretrained,
    unwrap_model,
)

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "CheckpointInfo",
    "ENTRY_POINT_GROUP",
    "ModelEntry",
    "ModelSpec",
    "PartEntry",
    "PartRegistry",
    "PretrainedEntry",
    "RegistrationModel",
    "RegistrationOutput",
    "check_model_kwargs",
    "checkpoint_info",
    "create_model",
    "default_pretrained",
    "import_models",
    "is_model",
    "list_models",
    "list_pretrained",
    "load_model",
    "load_plugins",
    "load_pretrained",
    "loss_total",
    "model_device",
    "model_entry",
    "model_sensor",
    "model_spec",
    "pretrained_card",
    "pretrained_entry",
    "pretrained_path",
    "register",
    "register_checkpoint_format",
    "register_model",
    "register_pretrained",
    "save_model",
    "unwrap_model",
]
