"""Lazy re-exports for package ``__init__`` modules.

A package lists the public names it re-exports and the module each comes from;
:func:`lazy_exports` returns the module-level ``__getattr__`` and ``__dir__`` that import
that module on first access.  ``import convexmpc`` (or ``import convexmpc.errors``) then
costs nothing beyond the modules actually used: no QP solver and no torch is loaded until a
controller or a network is asked for.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["lazy_exports"]


def lazy_exports(
    package: str, namespace: dict[str, Any], exports: Mapping[str, str]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``__getattr__`` and ``__dir__`` for ``package`` that import ``exports[name]`` on first use.

    Parameters
    ----------
    package
        The package's ``__name__``.
    namespace
        The package's ``globals()``: an imported name is cached there, so the next access
        is a plain attribute lookup.
    exports
        Public name -> the module that defines it.
    """

    def __getattr__(name: str) -> Any:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(exports))

    return __getattr__, __dir__
