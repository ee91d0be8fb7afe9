"""The bundled weights: RegFormer++ trained on the simulator (see weights/*.json).

They are registered in the model registry (``lidarreg.list_pretrained()``) as the default
weights of the commands; :func:`load_pretrained`, :func:`pretrained_path` and
:func:`pretrained_card` are those of :mod:`lidarreg.models.registry`.
"""

from __future__ import annotations

from pathlib import Path

from lidarreg.models.registry import load_pretrained, pretrained_card, pretrained_path, register_pretrained

__all__ = ["DEFAULT", "PRETRAINED", "WEIGHTS_DIR", "load_pretrained", "pretrained_card", "pretrained_path"]

#: the folder of the bundled checkpoints
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"

#: name of a bundled checkpoint -> file name in ``recipes/weights``
PRETRAINED = {
    "regformer_pp_kitti_sim": "regformer_pp_kitti_sim.safetensors",
}

#: the weights the commands use when given no model
DEFAULT = "regformer_pp_kitti_sim"

for _name, _file in PRETRAINED.items():
    register_pretrained(_name, WEIGHTS_DIR / _file, default=_name == DEFAULT)
