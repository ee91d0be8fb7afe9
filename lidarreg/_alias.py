"""Module aliases: an old import path that is the very module of its new home."""

from __future__ import annotations

import importlib
import sys

__all__ = ["alias"]


def alias(name: str, target: str) -> None:
    """Make module ``name`` the module ``target`` (same object: same classes, same state).

    Called from the alias module itself; its loaded submodules are aliased too, so that
    ``import name.sub`` finds ``target.sub`` instead of loading a second copy.
    """
    module = importlib.import_module(target)
    sys.modules[name] = module
    prefix = target + "."
    for key, sub in list(sys.modules.items()):
        if key.startswith(prefix):
            sys.modules.setdefault(name + key[len(target):], sub)
