"""Package names loaded on first use (PEP 562), so importing a package costs nothing until one
of its names is asked for.

The command line builds its parser and the policy registry lists its policies without torch;
``ultrahit.models`` and ``ultrahit.training`` therefore name their public objects here and load
a submodule only when one of its names is first read.
"""
from __future__ import annotations

import importlib
from typing import Any, Callable, Mapping


def lazy_names(package: str, namespace: dict[str, Any],
               homes: Mapping[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package``, whose names live in the submodules ``homes``
    gives (name -> submodule); a loaded name is kept in ``namespace`` (the package's globals)."""

    def getattr_(name: str) -> Any:
        if name not in homes:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f".{homes[name]}", package), name)
        namespace[name] = value
        return value

    def dir_() -> list[str]:
        return sorted(set(namespace) | set(homes))

    return getattr_, dir_
