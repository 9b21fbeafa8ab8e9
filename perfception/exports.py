"""A package's public names, imported from their modules on first use.

A package ``__init__`` lists its entry points once (name -> the module that
defines it) and gets ``__all__``, ``__getattr__`` and ``__dir__`` from
:func:`lazy_exports`: ``from perfception.radiance import Fitter`` works,
while ``import perfception.radiance.config`` imports no torch, Open3D or
Ray that the config does not need.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable


def lazy_exports(package: str, where: dict[str, str]) -> tuple[list[str], Callable, Callable]:
    """``(__all__, __getattr__, __dir__)`` for ``package`` whose public names
    are ``where``'s keys, each defined in the submodule its value names
    (relative to the package: ``"train.fitter"``)."""
    names = sorted(where)

    def __getattr__(name: str):
        if name not in where:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f".{where[name]}", package), name)
        setattr(importlib.import_module(package), name, value)
        return value

    def __dir__() -> list[str]:
        return names

    return names, __getattr__, __dir__
