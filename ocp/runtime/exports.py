"""Lazy package exports: a sub-package names its public objects without importing its modules."""

from __future__ import annotations

from importlib import import_module
from typing import Any, Callable

__all__ = ["lazy_exports"]


def lazy_exports(package: str, exports: dict[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """The module-level ``__getattr__`` and ``__dir__`` (PEP 562) of ``package``.

    Parameters
    ----------
    package : the package's dotted name (its ``__name__``)
    exports : public name -> the name of the module of ``package`` that defines it

    ``package.NAME`` imports ``package.MODULE`` on first use and returns its ``NAME``.
    """
    def __getattr__(name: str) -> Any:
        if name not in exports:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(import_module(f"{package}.{exports[name]}"), name)

    def __dir__() -> list[str]:
        return sorted(exports)

    return __getattr__, __dir__
