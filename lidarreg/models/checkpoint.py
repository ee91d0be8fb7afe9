"""Checkpoints of any registered model: the name, the keyword arguments and the weights in one
safetensors file.

:func:`save_model` writes the model's registered name and its builder's keyword arguments
(JSON) into the safetensors header, beside the weights, the lidarreg version and the module
that registers the model; :func:`load_model` rebuilds the model with
:func:`lidarreg.create_model` and loads the weights strictly. A model that is not registered
yet when its checkpoint is read is looked up in the ``lidarreg.models`` entry points, then in
the module the checkpoint records.

Older formats are read through readers that packages register with
:func:`register_checkpoint_format` (the recipes read the ``lidarreg-regformer-1`` files of
earlier versions, which stored a RegFormer configuration).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from . import registry

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "CheckpointInfo",
    "checkpoint_info",
    "load_model",
    "register_checkpoint_format",
    "save_model",
]

#: the ``format`` entry of a model checkpoint's header
CHECKPOINT_FORMAT = "lidarreg-model-1"

_FORMATS: dict[str, Callable[[Mapping[str, str]], tuple[str, dict[str, Any]]]] = {}


class CheckpointError(RuntimeError):
    """A checkpoint cannot be read or does not match the model it describes."""


@dataclass(frozen=True)
class CheckpointInfo:
    """What a checkpoint's header says.

    Attributes:
        name: the registered model name.
        kwargs: the builder's keyword arguments.
        module: the module that registered the model ("" if unknown).
        metadata: the whole header (strings), extra entries included.
        imports: further modules to import before the model is rebuilt (those that register
            the parts inside it, e.g. a user's backbone).
    """

    name: str
    kwargs: dict[str, Any]
    module: str
    metadata: dict[str, str]
    imports: tuple[str, ...] = ()


def register_checkpoint_format(format: str, reader: Callable[[Mapping[str, str]], tuple[str, dict[str, Any]]]) -> None:
    """Read checkpoints whose header has ``format``: ``reader(metadata) -> (model name, kwargs)``."""
    _FORMATS[format] = reader


# ------------------------------------------------------------------------------------ saving
def _jsonable(value: Any, where: str) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name), f"{where}.{f.name}") for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if hasattr(value, "item") and type(value).__module__ == "numpy":
        return value.item()
    raise TypeError(f"save_model: keyword argument {where} = {value!r} cannot be stored in a checkpoint; a saved "
                    "model's builder takes JSON values (numbers, strings, lists, mappings) or dataclasses")


def _spec_of(model: Any) -> registry.ModelSpec:
    hook = getattr(model, "checkpoint_spec", None)
    spec = hook() if callable(hook) else registry.model_spec(model)
    if spec is None:
        raise ValueError(f"save_model needs a registered model: build the {type(model).__name__} with "
                         "lidarreg.create_model(name, ...) (register its builder with @register_model)")
    return spec


def save_model(model: Any, path: str | os.PathLike[str], *, extra: Mapping[str, str] | None = None) -> Path:
    """Write a registered model to ``path`` atomically (temp file + rename).

    The header holds the format tag, the model's name and keyword arguments (its
    ``model_spec``, from :func:`lidarreg.create_model`, or what its ``checkpoint_spec()``
    method returns), the module that registers it, the modules its spec names in ``imports``
    (e.g. the one that registers a user's backbone inside it) and the lidarreg version;
    ``extra`` adds string entries (e.g. the training step).

    Raises:
        ValueError: a model that was not built by :func:`lidarreg.create_model`.
        TypeError: keyword arguments that are not JSON values or dataclasses.
    """
    from safetensors.torch import save_file

    import lidarreg

    model = registry.unwrap_model(model)
    spec = _spec_of(model)
    kwargs = _jsonable(dict(spec.kwargs), "kwargs")
    entry = registry.model_entry(spec.name)
    meta = {"format": CHECKPOINT_FORMAT, "model": spec.name, "kwargs": json.dumps(kwargs), "module": entry.module,
            "lidarreg_version": lidarreg.__version__, **{str(k): str(v) for k, v in (extra or {}).items()}}
    if spec.imports:
        meta["imports"] = json.dumps(list(spec.imports))
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    os.close(fd)
    try:
        save_file(tensors, tmp, metadata=meta)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; a checkpoint is an ordinary file
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


# ----------------------------------------------------------------------------------- loading
def _read_metadata(path: Path) -> dict[str, str]:
    from safetensors import safe_open

    if not path.exists():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            return dict(f.metadata() or {})
    except Exception as exc:  # noqa: BLE001 - any parse error is a bad checkpoint
        raise CheckpointError(f"{path} is not a readable safetensors checkpoint: {exc}") from exc


def _info(path: Path, meta: dict[str, str]) -> CheckpointInfo:
    fmt = meta.get("format")
    if fmt == CHECKPOINT_FORMAT and "model" in meta:
        try:
            kwargs = json.loads(meta.get("kwargs", "{}"))
        except ValueError as exc:
            raise CheckpointError(f"{path}: the keyword arguments in its header are not JSON: {exc}") from None
        try:
            imports = tuple(str(m) for m in json.loads(meta.get("imports", "[]")))
        except (TypeError, ValueError) as exc:
            raise CheckpointError(f"{path}: the imports in its header are not a JSON list: {exc}") from None
        return CheckpointInfo(meta["model"], kwargs, meta.get("module", ""), meta, imports)
    if fmt not in _FORMATS:
        registry.load_plugins()  # a package may read this format
    if fmt in _FORMATS:
        try:
            name, kwargs = _FORMATS[fmt](meta)
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"{path}: a {fmt} checkpoint whose header cannot be read: {exc}") from None
        return CheckpointInfo(name, dict(kwargs), meta.get("module", ""), meta)
    raise CheckpointError(f"{path} is not a lidarreg checkpoint (format {fmt!r})")


def checkpoint_info(path: str | os.PathLike[str]) -> CheckpointInfo:
    """The model name, keyword arguments and header of a checkpoint, without reading the weights.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: not a readable lidarreg checkpoint.
    """
    path = Path(path)
    return _info(path, _read_metadata(path))


def _resolve(info: CheckpointInfo, path: Path) -> None:
    """Make sure the checkpoint's model and its parts are registered (its recorded imports, entry
    points, then its recorded module)."""
    for module in info.imports:
        if module.startswith("__") or module in sys.modules:
            continue
        try:
            registry.import_models([module])
        except ImportError as exc:
            raise CheckpointError(f"{path} holds model {info.name!r}, whose parts are registered by module {module}, "
                                  f"which cannot be imported here ({exc}); put it on the path or import it first"
                                  ) from None
    if registry.is_model(info.name):
        return
    if info.module and not info.module.startswith("__"):
        try:
            registry.import_models([info.module])
        except ImportError as exc:
            raise CheckpointError(f"{path} holds model {info.name!r}, registered by module {info.module}, which cannot "
                                  f"be imported here ({exc}); put it on the path or import it first") from None
    if not registry.is_model(info.name):
        raise CheckpointError(f"{path} holds model {info.name!r}, which is not registered here (import the module that "
                              "registers it: model.imports in a training config, --import on the command line)")


def load_model(path: str | os.PathLike[str], *, map_location: Any = "cpu", expect: str | None = None,
               **kwargs: Any) -> Any:
    """Rebuild the exact model of a checkpoint and load its weights strictly.

    Args:
        path: a file written by :func:`save_model` (or an older format a package reads).
        map_location: the device of the returned model.
        expect: the model name the checkpoint must hold (None: any).
        kwargs: changes to the stored keyword arguments (e.g. ``sensor="vlp16"``: the same
            weights on another sensor); the weights must still fit.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: not a lidarreg checkpoint, another model than ``expect``, a model
            that is not registered, or weights that do not match the model it builds
            (missing / unexpected / mis-shaped tensors, listed).
    """
    from safetensors import safe_open

    import lidarreg

    path = Path(path)
    meta = _read_metadata(path)
    info = _info(path, meta)
    if expect is not None and info.name != expect:
        raise CheckpointError(f"{path} holds model {info.name!r}, not {expect!r}")
    _resolve(info, path)
    try:
        model = registry.create_model(info.name, **{**info.kwargs, **kwargs})
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: model {info.name!r} cannot be built from the checkpoint's keyword arguments: "
                              f"{exc}") from None
    with safe_open(str(path), framework="pt", device="cpu") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    shapes = [f"{k}: checkpoint {tuple(tensors[k].shape)} vs model {tuple(v.shape)}"
              for k, v in expected.items() if k in tensors and tensors[k].shape != v.shape]
    if missing or unexpected or shapes:
        raise CheckpointError(
            f"{path} does not match its model {info.name} (lidarreg {meta.get('lidarreg_version')} wrote it, this is "
            f"{lidarreg.__version__}): missing {missing[:10]}, unexpected {unexpected[:10]}, shape mismatches {shapes[:10]}"
        )
    model.load_state_dict(tensors, strict=True)
    return model.to(map_location)
