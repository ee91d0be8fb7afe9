"""The model protocol: what a registration network does, so that the toolkit does the rest.

A registration network is an ``nn.Module`` with two methods:

* ``forward(source, target) -> RegistrationOutput``: ``source`` and ``target`` are a batch
  of ``B`` pairs, two lists of ``(N_i, 3+)`` point tensors (x, y, z first) on the model's
  device; :attr:`RegistrationOutput.transform` is the ``(B, 4, 4)`` pose that maps each
  source into its target's frame;
* ``loss(output, T_gt) -> loss``: the training loss against the ``(B, 4, 4)`` ground truth,
  a scalar tensor or an object whose ``total`` is one (like
  :class:`lidarreg.RegistrationLossOutput`, whose per-level terms the trainer logs).

Registering one pair (:func:`register`), training (``lidarreg train``), checkpoints
(:func:`lidarreg.save_model`), validation, evaluation and benchmarks (``lidarreg eval``,
``register``, ``odometry``, ``bench``) work for every network that does these two things;
:class:`RegistrationModel` adds ``model.register(source, target)`` as a method.

Optional, used where present: ``forward(..., init_pose=(q, t))`` (the validation's
true-pose injection), ``output.poses`` / ``output.transforms`` with one pose per level,
finest first (per-level validation errors), ``output.attention``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from torch import Tensor, nn

__all__ = ["RegistrationModel", "RegistrationOutput", "loss_total", "model_device", "model_sensor", "register",
           "register_output"]


@dataclass
class RegistrationOutput:
    """What a registration network returns for a batch of pairs.

    Attributes:
        transform: (B, 4, 4) the pose that maps source points into the target frame (for a
            network with several levels, the level it outputs; RegFormer: ``output_level``).
        poses: ``[(q, t), ...]`` one pose per level, finest first; q (B, 4) unit
            (w, x, y, z), t (B, 3). Default: the pose of ``transforms``.
        transforms: the poses as (B, 4, 4), finest first. Default: those of ``poses``, or
            ``[transform]``.
        attention: optional per-pixel attention of the network's pose head (RegFormer: the
            level-3 weights, the paper's Fig. 10), else None.
        confidence: optional (B,) float in [0, 1], how far ``transform`` can be trusted
            (RegFormer: :class:`lidarreg.layers.confidence.PoseConfidence`), else None.
        accepted: optional (B,) bool, the confidence at or above the network's threshold.
    """

    transform: Tensor
    poses: list[tuple[Tensor, Tensor]] | None = None
    transforms: list[Tensor] | None = None
    attention: Tensor | None = None
    confidence: Tensor | None = None
    accepted: Tensor | None = None

    def __post_init__(self) -> None:
        if self.transforms is None:
            if self.poses is not None:
                from ..geometry import se3_from_qt

                self.transforms = [se3_from_qt(q, t) for q, t in self.poses]
            else:
                self.transforms = [self.transform]
        if self.poses is None:
            from ..geometry import se3_to_qt

            self.poses = [se3_to_qt(T) for T in self.transforms]


def loss_total(loss: Any) -> Tensor:
    """The scalar training loss of a model's ``loss(output, T_gt)``: the tensor, or its ``total``."""
    total = getattr(loss, "total", loss)
    if not hasattr(total, "backward"):
        raise TypeError(f"model.loss(output, T_gt) must return a tensor or an object with .total, got {type(loss).__name__}")
    return total


def model_device(model: nn.Module) -> Any:
    """The device of a model's first parameter (or buffer); the CPU for a model without any."""
    import torch

    for t in model.parameters():
        return t.device
    for t in model.buffers():
        return t.device
    return torch.device("cpu")


def model_sensor(model: Any) -> Any:
    """The sensor a model projects its points with, or None.

    ``model.sensor``, else ``model.config.sensor`` (the recipes), else the ``sensor`` of the
    first :class:`lidarreg.RangeProjection` among its modules. A preset name or a
    :class:`lidarreg.Sensor`; the trainer simulates this sensor when the config names none.
    """
    sensor = getattr(model, "sensor", None)
    if sensor is None:
        sensor = getattr(getattr(model, "config", None), "sensor", None)
    if sensor is None and hasattr(model, "modules"):
        from ..layers.projection import RangeProjection

        for m in model.modules():
            if isinstance(m, RangeProjection):
                return m.sensor
    return sensor


def _as_points(x: Any, device: Any) -> Any:
    import numpy as np
    import torch

    if isinstance(x, torch.Tensor):
        return x.to(device)
    a = np.asarray(x)
    if a.dtype.kind == "f":
        a = a.astype(np.float32, copy=False)
    return torch.from_numpy(np.ascontiguousarray(a)).to(device)


def _ordinary(out: RegistrationOutput) -> RegistrationOutput:
    """``out`` with its inference-mode tensors copied into ordinary ones (which autograd may save)."""
    def copy(x):
        return x.clone() if x is not None else None

    return replace(
        out, transform=copy(out.transform),
        poses=None if out.poses is None else [(copy(q), copy(t)) for q, t in out.poses],
        transforms=None if out.transforms is None else [copy(T) for T in out.transforms],
        attention=copy(out.attention), confidence=copy(out.confidence), accepted=copy(out.accepted))


def register_output(model: nn.Module, source: Any, target: Any) -> RegistrationOutput:
    """The :class:`RegistrationOutput` of one pair (a batch of one) with any protocol model.

    The model runs in eval mode under ``torch.inference_mode`` (the mode of every module is
    restored after); numpy inputs become float32 tensors on the model's device. The output's
    tensors are ordinary tensors (copied out of inference mode), usable anywhere.
    """
    import torch

    device = model_device(model)
    modules = list(model.modules())
    modes = [m.training for m in modules]
    switch = any(modes)  # (switching a network of hundreds of modules costs milliseconds: only when needed)
    if switch:
        model.eval()
    try:
        with torch.inference_mode():  # (no autograd bookkeeping at all: a registration runs ~7 % faster)
            out = model([_as_points(source, device)], [_as_points(target, device)])
        return _ordinary(out)
    finally:
        if switch:
            for m, mode in zip(modules, modes):
                m.training = mode


def register(model: nn.Module, source: Any, target: Any) -> Any:
    """Register one pair with any protocol model: the (4, 4) pose mapping ``source`` into ``target``'s frame.

    The model runs in eval mode without gradients (the mode of every module is restored
    after) on a batch of one pair; numpy inputs become float32 tensors on the model's device.
    :func:`register_output` gives the whole output (the confidence of networks that report one).

    Args:
        model: a network following the protocol (see the module docstring).
        source, target: (N, 3+) and (M, 3+) points, numpy arrays or tensors.

    Returns:
        A float64 numpy array for a numpy ``source``, else a tensor on the source's device.
    """
    import numpy as np
    import torch

    T = register_output(model, source, target).transform[0]
    if isinstance(source, np.ndarray):
        return T.double().cpu().numpy()
    return T.to(source.device) if isinstance(source, torch.Tensor) else T


class RegistrationModel:
    """Mixin for protocol models: ``model.register(source, target)`` is :func:`register`.

    >>> class MyNet(RegistrationModel, nn.Module): ...  # doctest: +SKIP
    """

    def register(self, source: Any, target: Any) -> Any:
        """Register one pair: (N, 3+) arrays or tensors -> the (4, 4) source -> target pose (:func:`register`)."""
        return register(self, source, target)  # type: ignore[arg-type]
