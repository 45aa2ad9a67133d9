"""Names that moved to another module stay importable from the old one, with a warning."""

from __future__ import annotations

import importlib
import warnings


def module_getattr(module: str, table: dict[str, str]):
    """A module ``__getattr__`` (PEP 562) for ``module`` that serves the names of ``table``
    (name -> the module it moved to) with a DeprecationWarning: ``__getattr__ = module_getattr(
    __name__, {...})``."""

    def __getattr__(name: str) -> object:
        return moved(module, name, table)

    return __getattr__


def moved(module: str, name: str, table: dict[str, str]) -> object:
    """The object ``name`` of the module ``table[name]``, with a DeprecationWarning naming it
    (for the module ``__getattr__`` of ``module``); AttributeError for other names."""
    target = table.get(name)
    if target is None:
        raise AttributeError(f"module {module!r} has no attribute {name!r}")
    warnings.warn(f"{module}.{name} is deprecated: use {target}.{name}", DeprecationWarning, stacklevel=4)
    return getattr(importlib.import_module(target), name)
