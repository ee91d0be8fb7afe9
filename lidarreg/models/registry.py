"""The model registry: every network is a named builder function (timm's habit).

A **builder** is any function that returns an ``nn.Module`` following the model protocol
(:mod:`lidarreg.models.protocol`); its keyword arguments are the network's settings.
Registering it makes the network known by name to :func:`create_model`, to checkpoints
(:func:`lidarreg.models.save_model` stores the name and the keyword arguments) and to
every command of ``lidarreg`` (``train``, ``eval``, ``register``, ``odometry``, ``bench``)::

    import lidarreg

    @lidarreg.register_model                     # the function's name is the model's name
    def tiny_net(sensor="vlp16", depth=2):
        return TinyNet(sensor, depth)

    model = lidarreg.create_model("tiny_net", depth=1)
    lidarreg.list_models("tiny_*")               # ['tiny_net']

Where networks come from:

* modules that register them when imported (``recipes`` registers RegFormer and
  RegFormer++; a user's own file, named in a training config's ``model.imports`` or a
  command's ``--import``);
* installed packages, through the entry-point group ``lidarreg.models``: each entry point
  names a module (or an object) that registers networks when loaded. The entry points are
  loaded the first time a name is not found or the registry is listed, so a package adds
  networks to ``lidarreg train`` and the CLI without any change here. ``recipes``
  registers itself this way::

      [project.entry-points."lidarreg.models"]
      recipes = "recipes"

Pretrained weights are registered by name too (:func:`register_pretrained`): a checkpoint
file and, optionally, a JSON card that describes it.

The parts inside a network are registered the same way (:class:`PartRegistry`): the
backbones of :mod:`lidarreg.backbones` (``@lidarreg.register_backbone``, entry-point group
``lidarreg.backbones``) and the associations of :mod:`lidarreg.layers.association`
(``@lidarreg.register_association``, group ``lidarreg.associations``).
"""

from __future__ import annotations

import dataclasses
import fnmatch
import importlib
import inspect
import json
import os
import sys
import warnings
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "ENTRY_POINT_GROUP",
    "ModelEntry",
    "ModelSpec",
    "PartEntry",
    "PartRegistry",
    "PretrainedEntry",
    "check_model_kwargs",
    "create_model",
    "default_pretrained",
    "import_models",
    "is_model",
    "list_models",
    "list_pretrained",
    "load_plugins",
    "load_pretrained",
    "model_entry",
    "model_spec",
    "pretrained_card",
    "pretrained_entry",
    "pretrained_path",
    "register_model",
    "register_pretrained",
    "unwrap_model",
]

#: the entry-point group through which installed packages register networks
ENTRY_POINT_GROUP = "lidarreg.models"


@dataclass(frozen=True)
class ModelEntry:
    """A registered network.

    Attributes:
        name: the model name.
        builder: the function building it from keyword arguments.
        paper_ref: where it comes from (a paper, a table), for listings.
        description: one line (default: the first line of the builder's docstring).
        config: optional ``config(**kwargs)`` that checks keyword arguments without building the
            network and returns its typed configuration (the recipes: a ``RegFormerConfig``).
    """

    name: str
    builder: Callable[..., Any]
    paper_ref: str = ""
    description: str = ""
    config: Callable[..., Any] | None = None

    @property
    def module(self) -> str:
        """The module that defines the builder (a checkpoint records it, to import it when loading)."""
        return getattr(self.builder, "__module__", "") or ""


@dataclass(frozen=True)
class ModelSpec:
    """What :func:`create_model` built: the registered name and the keyword arguments.

    :func:`create_model` attaches it to the model as ``model.model_spec``;
    :func:`lidarreg.models.save_model` stores it, :func:`lidarreg.models.load_model`
    rebuilds the model from it.
    """

    name: str
    kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
    imports: tuple[str, ...] = ()
    """Modules to import before the model is rebuilt (e.g. those that register a user's backbone
    inside it); a checkpoint records them beside the model's own module."""


@dataclass(frozen=True)
class PretrainedEntry:
    """Registered weights: a checkpoint file, the model it holds, and an optional card.

    Attributes:
        name: the name of the weights (``lidarreg register --model NAME``).
        path: the checkpoint file (written by :func:`lidarreg.models.save_model`).
        model: the registered model the weights are for; None: whatever the checkpoint records.
        card: a JSON file describing the weights (training, results); None: ``path`` with ``.json``.
    """

    name: str
    path: Path
    model: str | None = None
    card: Path | None = None


_MODELS: dict[str, ModelEntry] = {}
_PRETRAINED: dict[str, PretrainedEntry] = {}
_DEFAULT_PRETRAINED: list[str] = []
_PLUGINS = {"loaded": False}


# ----------------------------------------------------------------------------- registration
def _same_builder(a: Callable[..., Any], b: Callable[..., Any]) -> bool:
    """The same function defined again (a module imported twice, or reloaded)."""
    return (getattr(a, "__module__", None), getattr(a, "__qualname__", None)) == (
        getattr(b, "__module__", None), getattr(b, "__qualname__", None))


def _add(fn: Callable[..., Any], name: str, paper_ref: str, description: str, config: Callable[..., Any] | None
         ) -> Callable[..., Any]:
    if not callable(fn):
        raise TypeError(f"register_model needs a builder function, got {type(fn).__name__}")
    if not isinstance(name, str) or not name:
        raise ValueError(f"a model name must be a non-empty string, got {name!r}")
    old = _MODELS.get(name)
    if old is not None and not _same_builder(old.builder, fn):
        raise ValueError(f"model {name!r} is registered twice: by {old.module}.{old.builder.__qualname__} "
                         f"and by {fn.__module__}.{fn.__qualname__}")
    if not description:
        doc = inspect.getdoc(fn) or ""
        description = doc.strip().splitlines()[0] if doc.strip() else ""
    _MODELS[name] = ModelEntry(name, fn, paper_ref, description, config)
    return fn


def register_model(fn: Callable[..., Any] | str | None = None, paper_ref: str = "", *, name: str | None = None,
                   description: str = "", config: Callable[..., Any] | None = None) -> Any:
    """Register a builder function under its name (a decorator).

    Forms::

        @register_model                        # name = the function's name
        def my_net(**kwargs): ...

        @register_model("my_net_v2", "My paper, Table 3")     # a name and a paper reference
        @register_model(paper_ref="My paper", description="...", config=check_fn)

    The builder takes keyword arguments (JSON values or dataclasses, so that checkpoints can
    store them) and returns an ``nn.Module`` that follows the model protocol. A name
    registered again by another function is an error; the same function registered again
    (its module imported twice) replaces the entry.

    Args:
        fn: the builder (bare decorator), or the model's name.
        paper_ref: where the network comes from.
        name: the model's name (default: the function's name).
        description: one line (default: the first line of the docstring).
        config: ``config(**kwargs)`` that validates keyword arguments cheaply (without building
            the network) and returns a typed configuration; used by :func:`check_model_kwargs`.

    Returns:
        The builder, unchanged (bare form), or the decorator.
    """
    if callable(fn):
        return _add(fn, name or fn.__name__, paper_ref, description, config)
    if fn is not None:
        if not isinstance(fn, str):
            raise TypeError(f"register_model takes a builder function or a name, got {type(fn).__name__}")
        if name is not None and name != fn:
            raise ValueError(f"two names for one model: {fn!r} and name={name!r}")
        name = fn

    def deco(builder: Callable[..., Any]) -> Callable[..., Any]:
        return _add(builder, name or builder.__name__, paper_ref, description, config)

    return deco


def register_pretrained(name: str, path: str | os.PathLike[str], *, model: str | None = None,
                        card: str | os.PathLike[str] | None = None, default: bool = False) -> PretrainedEntry:
    """Register weights (a checkpoint file) by name.

    Args:
        name: the weights' name.
        path: the checkpoint (need not exist yet: :func:`pretrained_path` says when it is missing).
        model: the registered model they are for; None: the model the checkpoint records.
        card: a JSON card (default: ``path`` with the suffix ``.json``).
        default: these are the weights the commands use when given no model
            (the first registered weights are, until another registration says ``default``).
    """
    entry = PretrainedEntry(name, Path(path), model, Path(card) if card is not None else None)
    _PRETRAINED[name] = entry
    if default:
        _DEFAULT_PRETRAINED.insert(0, name)
    elif name not in _DEFAULT_PRETRAINED:
        _DEFAULT_PRETRAINED.append(name)
    return entry


# ----------------------------------------------------------------------------------- plugins
def _entry_points(group: str = ENTRY_POINT_GROUP) -> list[Any]:
    """The entry points of ``group``, from every installed distribution.

    Every distribution on the path is read (not only the first one of each name, as
    ``importlib.metadata.entry_points`` does), so that stale metadata left in a source folder
    does not hide the entry points of the installed package.
    """
    from importlib.metadata import distributions

    seen, out = set(), []
    for dist in distributions():
        for ep in dist.entry_points:
            if ep.group == group and (ep.name, ep.value) not in seen:
                seen.add((ep.name, ep.value))
                out.append(ep)
    return sorted(out, key=lambda e: e.name)


def load_plugins(*, force: bool = False) -> list[str]:
    """Load the entry points of the group ``lidarreg.models`` (once; ``force``: again).

    An entry point that fails to load is reported with a warning (naming it and the error),
    not raised: one broken package does not hide the others' networks.

    Returns:
        The names of the entry points loaded by this call.
    """
    if _PLUGINS["loaded"] and not force:
        return []
    _PLUGINS["loaded"] = True
    return _load_group(ENTRY_POINT_GROUP)


def _load_group(group: str) -> list[str]:
    """Load every entry point of ``group``; one that fails is a warning naming it, not an error."""
    loaded = []
    for ep in _entry_points(group):
        try:
            ep.load()
        except Exception as exc:  # noqa: BLE001 - a plugin's bug must not break the registry
            warnings.warn(f"the {group} entry point {ep.name} ({ep.value}) failed to load: "
                          f"{type(exc).__name__}: {exc}", stacklevel=3)
            continue
        loaded.append(ep.name)
    return loaded


def import_models(modules: Iterable[str]) -> list[Any]:
    """Import modules that register networks: dotted module names, or paths of ``.py`` files.

    A module name is imported as Python would from the working directory (the working
    directory is tried when the name is not found elsewhere); a file path puts its folder on
    ``sys.path`` and imports the file by its name, so that the networks it registers record
    an importable module in their checkpoints.

    Raises:
        ImportError: a module that cannot be imported (the message names it).
    """
    out = []
    for spec in modules:
        spec = str(spec)
        if spec.endswith(".py") or os.sep in spec or (os.altsep and os.altsep in spec):
            path = Path(spec).expanduser().resolve()
            if not path.is_file():
                raise ImportError(f"cannot import {spec}: no such file")
            folder = str(path.parent)
            if folder not in sys.path:
                sys.path.insert(0, folder)
            name = path.stem
        else:
            name = spec
        try:
            out.append(importlib.import_module(name))
            continue
        except ModuleNotFoundError as exc:
            cwd = os.getcwd()
            if exc.name != name.split(".")[0] or cwd in sys.path or "" in sys.path:
                raise ImportError(f"cannot import {spec}: {exc}") from exc
        sys.path.insert(0, os.getcwd())
        try:
            out.append(importlib.import_module(name))
        except ModuleNotFoundError as exc:
            raise ImportError(f"cannot import {spec}: {exc}") from exc
    return out


# ---------------------------------------------------------------------------------- queries
def _patterns(pattern: str | Iterable[str] | None) -> list[str] | None:
    if pattern is None or pattern == "":
        return None
    return [pattern] if isinstance(pattern, str) else list(pattern)


def _match(names: Iterable[str], pattern: str | Iterable[str] | None) -> list[str]:
    pats = _patterns(pattern)
    return sorted(n for n in names if pats is None or any(fnmatch.fnmatchcase(n, p) for p in pats))


def list_models(pattern: str | Iterable[str] | None = None, *, pretrained: bool = False) -> list[str]:
    """Registered model names, sorted.

    Args:
        pattern: a shell-style wildcard (``"regformer_pp_*"``, ``"*_kabsch"``) or several;
            None lists every model.
        pretrained: only the models that have registered weights.
    """
    load_plugins()
    names = _match(_MODELS, pattern)
    if pretrained:
        have = {_pretrained_model(e) for e in _PRETRAINED.values()}
        names = [n for n in names if n in have]
    return names


def list_pretrained(pattern: str | Iterable[str] | None = None) -> list[str]:
    """Names of the registered weights (wildcards as :func:`list_models`), sorted."""
    load_plugins()
    return _match(_PRETRAINED, pattern)


def is_model(name: str) -> bool:
    """Whether ``name`` is a registered model (entry points loaded if needed)."""
    if name in _MODELS:
        return True
    load_plugins()
    return name in _MODELS


def model_entry(name: str) -> ModelEntry:
    """The :class:`ModelEntry` of ``name``.

    Raises:
        ValueError: an unknown name (the message lists the registered ones).
    """
    if not is_model(name):
        raise ValueError(f"unknown model {name!r}; registered models: {', '.join(sorted(_MODELS)) or 'none'}"
                         " (a network of your own: import the module that registers it, e.g. model.imports "
                         "in a training config or --import on the command line)")
    return _MODELS[name]


def unwrap_model(model: Any) -> Any:
    """The model inside a ``DistributedDataParallel`` or ``torch.compile`` wrapper (``model`` itself otherwise)."""
    while True:
        if type(model).__name__ == "OptimizedModule" and hasattr(model, "_orig_mod"):
            model = model._orig_mod
        elif type(model).__name__ in ("DistributedDataParallel", "DataParallel") and hasattr(model, "module"):
            model = model.module
        else:
            return model


def model_spec(model: Any) -> ModelSpec | None:
    """The :class:`ModelSpec` :func:`create_model` attached to ``model`` (None for a model built otherwise)."""
    spec = getattr(unwrap_model(model), "model_spec", None)
    return spec if isinstance(spec, ModelSpec) else None


def check_model_kwargs(name: str, **kwargs: Any) -> Any:
    """Check keyword arguments of model ``name`` without building it.

    With the entry's ``config`` function, that function decides (and its result, the typed
    configuration, is returned); otherwise the arguments must bind to the builder's
    signature (None is returned).

    Raises:
        ValueError: an unknown model.
        TypeError: an unknown keyword (the message lists the valid ones) or a bad value.
    """
    entry = model_entry(name)
    if entry.config is not None:
        return entry.config(**kwargs)
    try:
        sig = inspect.signature(entry.builder)
    except (TypeError, ValueError):
        return None
    try:
        sig.bind(**kwargs)
    except TypeError as exc:
        valid = [p.name for p in sig.parameters.values() if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)]
        raise TypeError(f"{name}: {exc}; valid keyword arguments: {', '.join(valid) or 'none'}") from None
    return None


# ---------------------------------------------------------------------------------- building
def create_model(name: str, pretrained: bool | str = False, **kwargs: Any) -> Any:
    """Build a registered network.

    Args:
        name: a name of :func:`list_models`.
        pretrained: False: initial weights; True: the registered weights of this model;
            a name of :func:`list_pretrained` or the path of a checkpoint: those weights
            (which must be of model ``name``).
        kwargs: the builder's keyword arguments (with ``pretrained``: changes to the
            checkpoint's, e.g. another ``sensor``).

    Returns:
        The model, with ``model.model_spec`` (:class:`ModelSpec`) recording how it was built.

    Raises:
        ValueError: an unknown model, or no weights for it.
        TypeError: keyword arguments the builder does not take.
    """
    entry = model_entry(name)
    if pretrained is not False and pretrained is not None:
        from .checkpoint import load_model

        path = _pretrained_file(name, pretrained)
        return load_model(path, expect=name, **kwargs)
    model = entry.builder(**kwargs)
    try:
        model.model_spec = ModelSpec(name, dict(kwargs))
    except AttributeError:  # a builder returning an object that takes no attributes
        pass
    return model


# --------------------------------------------------------------------------------- pretrained
def default_pretrained() -> str | None:
    """The name of the default weights (what the commands use when given no model), or None."""
    load_plugins()
    for name in _DEFAULT_PRETRAINED:
        if name in _PRETRAINED:
            return name
    return None


def pretrained_entry(name: str | None = None) -> PretrainedEntry:
    """The :class:`PretrainedEntry` of ``name`` (None: the default weights).

    Raises:
        ValueError: unknown weights, or none registered.
    """
    load_plugins()
    if name is None:
        name = default_pretrained()
        if name is None:
            raise ValueError("no pretrained weights are registered (install a package that provides them, e.g. "
                             "this project's recipes)")
    if name not in _PRETRAINED:
        raise ValueError(f"unknown pretrained weights {name!r}; registered: {', '.join(sorted(_PRETRAINED)) or 'none'}")
    return _PRETRAINED[name]


def pretrained_path(name: str | None = None) -> Path:
    """The checkpoint file of registered weights (None: the default ones).

    Raises:
        ValueError: unknown weights.
        FileNotFoundError: the file is missing (the message names it).
    """
    entry = pretrained_entry(name)
    if not entry.path.exists():
        raise FileNotFoundError(f"the bundled weights {entry.path} are missing (train them with docs/training.md)")
    return entry.path


def pretrained_card(name: str | None = None) -> dict[str, Any]:
    """The JSON card of registered weights (training, results), or ``{}`` without one."""
    entry = pretrained_entry(name)
    card = entry.card if entry.card is not None else entry.path.with_suffix(".json")
    return json.loads(card.read_text()) if card.exists() else {}


def load_pretrained(name: str | None = None, *, map_location: Any = "cpu", **kwargs: Any) -> Any:
    """Registered weights as a model in eval mode (None: the default weights).

    ``kwargs`` change the checkpoint's keyword arguments (e.g. ``sensor="vlp16"``).
    """
    from .checkpoint import load_model

    entry = pretrained_entry(name)
    return load_model(pretrained_path(entry.name), map_location=map_location, expect=entry.model,
                      **kwargs).eval()


def _pretrained_model(entry: PretrainedEntry) -> str | None:
    if entry.model is not None:
        return entry.model
    if not entry.path.exists():
        return None
    from .checkpoint import CheckpointError, checkpoint_info

    try:
        return checkpoint_info(entry.path).name
    except (CheckpointError, OSError):
        return None


def _pretrained_file(name: str, pretrained: bool | str) -> Path:
    """The checkpoint of ``create_model(name, pretrained=...)``."""
    if pretrained is True:
        load_plugins()
        candidates = [e for e in _PRETRAINED.values() if _pretrained_model(e) == name]
        if not candidates:
            raise ValueError(f"no pretrained weights for model {name!r}; models with weights: "
                             f"{', '.join(list_models(pretrained=True)) or 'none'}")
        order = {n: i for i, n in enumerate(_DEFAULT_PRETRAINED)}
        best = min(candidates, key=lambda e: order.get(e.name, len(order)))
        return pretrained_path(best.name)
    if isinstance(pretrained, (str, os.PathLike)):
        load_plugins()
        if str(pretrained) in _PRETRAINED:
            return pretrained_path(str(pretrained))
        path = Path(pretrained)
        if path.exists():
            return path
        raise ValueError(f"pretrained={pretrained!r} is neither registered weights ({', '.join(list_pretrained())}) "
                         "nor a checkpoint file")
    raise TypeError(f"pretrained must be a bool, a name of list_pretrained() or a path, got {pretrained!r}")


# ------------------------------------------------------------------------------------ parts
@dataclass(frozen=True)
class PartEntry:
    """A registered part of a network (a backbone, an association).

    Attributes:
        name: the part's name.
        builder: the class or function that builds it from keyword settings.
        description: one line (the first line of the builder's docstring).
    """

    name: str
    builder: Callable[..., Any]
    description: str = ""

    @property
    def module(self) -> str:
        """The module that defines the builder (a checkpoint records it, to import it when loading)."""
        return getattr(self.builder, "__module__", "") or ""

    def settings(self) -> list[str]:
        """The keyword settings the builder takes (its named parameters)."""
        try:
            sig = inspect.signature(self.builder)
        except (TypeError, ValueError):
            return []
        return [p.name for p in sig.parameters.values() if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)]

    def takes(self, setting: str) -> bool:
        """Whether the builder takes the keyword ``setting`` (a ``**kwargs`` builder takes every one)."""
        try:
            sig = inspect.signature(self.builder)
        except (TypeError, ValueError):
            return True
        if any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values()):
            return True
        return setting in self.settings()


class PartRegistry(Mapping):
    """A registry of one kind of part: name -> builder, like the model registry.

    It is a read-only mapping of the registered names to their builders (classes or functions
    that take keyword settings); iterating it loads the entry points of its group first, so
    that a package adds parts without any change here::

        [project.entry-points."lidarreg.backbones"]
        my_backbones = "my_package.backbones"     # a module that registers backbones when imported

    Args:
        kind: what the parts are, for messages ("backbone").
        group: the entry-point group of installed packages' parts.
        fixed: settings that the network passes itself, never a user (an association's ``dim``):
            not listed among the settings, not checked.
    """

    def __init__(self, kind: str, group: str, fixed: tuple[str, ...] = ()) -> None:
        self.kind = kind
        self.group = group
        self.fixed = tuple(fixed)
        self._entries: dict[str, PartEntry] = {}
        self._plugins_loaded = False

    # --------------------------------------------------------------------- registration
    def register(self, fn: Callable[..., Any] | str | None = None, *, name: str | None = None) -> Any:
        """Register a builder under its name (a decorator): ``@register`` or ``@register("name")``.

        The builder is a class or a function whose keyword arguments are the part's settings;
        the name is the function's or class's ``__name__`` unless given. A name registered
        again by another builder is an error; the same builder again (its module imported
        twice) replaces the entry.
        """
        if callable(fn):
            return self._add(fn, name or fn.__name__)
        if fn is not None:
            if not isinstance(fn, str):
                raise TypeError(f"register_{self.kind} takes a class, a function or a name, got {type(fn).__name__}")
            if name is not None and name != fn:
                raise ValueError(f"two names for one {self.kind}: {fn!r} and name={name!r}")
            name = fn
        return lambda builder: self._add(builder, name or builder.__name__)

    def _add(self, fn: Callable[..., Any], name: str) -> Callable[..., Any]:
        if not callable(fn):
            raise TypeError(f"register_{self.kind} needs a class or a function, got {type(fn).__name__}")
        if not isinstance(name, str) or not name:
            raise ValueError(f"a {self.kind} name must be a non-empty string, got {name!r}")
        old = self._entries.get(name)
        if old is not None and not _same_builder(old.builder, fn):
            raise ValueError(f"{self.kind} {name!r} is registered twice: by {old.module}.{old.builder.__qualname__} "
                             f"and by {fn.__module__}.{fn.__qualname__}")
        doc = (inspect.getdoc(fn) or "").strip()
        self._entries[name] = PartEntry(name, fn, doc.splitlines()[0] if doc else "")
        return fn

    # -------------------------------------------------------------------------- lookup
    def load_plugins(self, *, force: bool = False) -> list[str]:
        """Load the entry points of :attr:`group` (once; ``force``: again); returns their names."""
        if self._plugins_loaded and not force:
            return []
        self._plugins_loaded = True
        return _load_group(self.group)

    def entry(self, name: str) -> PartEntry:
        """The :class:`PartEntry` of ``name``.

        Raises:
            TypeError: a name that is not a string.
            ValueError: an unknown name (the message lists the registered ones).
        """
        if not isinstance(name, str):
            raise TypeError(f"a {self.kind} name must be a str, one of {', '.join(self.names())}; "
                            f"got {type(name).__name__}")
        if name not in self._entries:
            self.load_plugins()
        if name not in self._entries:
            raise ValueError(f"unknown {self.kind} {name!r}; registered {self.kind}s: {', '.join(self.names())} "
                             f"(one of your own: import the module that registers it, e.g. model.imports in a "
                             f"training config or --import on the command line)")
        return self._entries[name]

    def names(self, pattern: str | Iterable[str] | None = None) -> list[str]:
        """Registered names, sorted (shell-style wildcards as :func:`list_models`)."""
        self.load_plugins()
        return _match(self._entries, pattern)

    def check(self, name: str, settings: Mapping[str, Any]) -> None:
        """Check that part ``name`` takes every one of ``settings``, without building it.

        Raises:
            ValueError: an unknown name.
            TypeError: a setting the builder does not take (the message names it, the part and
                the settings it takes).
        """
        entry = self.entry(name)
        unknown = [k for k in settings if k in self.fixed or not entry.takes(k)]
        if unknown:
            valid = [s for s in entry.settings() if s not in self.fixed]
            fixed = [k for k in unknown if k in self.fixed]
            note = f" ({', '.join(fixed)}: set by the network)" if fixed else ""
            raise TypeError(f"{self.kind} {name!r} takes no setting {', '.join(map(repr, unknown))}{note}; "
                            f"its settings: {', '.join(valid) or 'none'}")

    def create(self, name: str, /, **settings: Any) -> Any:
        """Build part ``name`` with keyword ``settings`` (checked against the builder's signature first)."""
        self.check(name, {k: v for k, v in settings.items() if k not in self.fixed})
        return self.entry(name).builder(**settings)

    # --------------------------------------------------------------------- the mapping
    def __getitem__(self, name: str) -> Callable[..., Any]:
        if not isinstance(name, str):
            raise KeyError(name)
        try:
            return self.entry(name).builder
        except ValueError:
            raise KeyError(name) from None

    def __iter__(self):
        return iter(self.names())

    def __len__(self) -> int:
        return len(self.names())

    def __repr__(self) -> str:
        return f"PartRegistry({self.kind!r}: {', '.join(self.names())})"
