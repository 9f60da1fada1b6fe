"""Lazy package exports: a sub-package offers its modules' public names without importing its modules.

A sub-package's ``__init__`` is its docstring and
``__getattr__, __dir__ = lazy_exports(__name__, __file__)``: every name of a module's ``__all__`` is then
importable from the package, and ``package.NAME`` imports that module on first use, so that importing the
package costs nothing and what a cache key hashes stays what is imported. The names come from the
modules' own ``__all__`` (read from their source), so the package's list cannot go stale; a name that
several of its modules define, or that names one of its modules, is imported from the module.
"""

from __future__ import annotations

import ast
from functools import lru_cache
from importlib import import_module
from pathlib import Path
from typing import Any, Callable

__all__ = ["public_names", "lazy_exports"]


@lru_cache(maxsize=None)
def public_names(folder: str) -> dict[str, str]:
    """Public name -> module, from the literal ``__all__`` of every module of the package in ``folder``;
    names defined by several modules are left out, and so are names of its modules (``ocp.model.pi_cascade``
    is the module: once imported, a submodule is the package's attribute of its name)."""
    found: dict[str, list[str]] = {}
    paths = [p for p in sorted(Path(folder).glob("*.py")) if p.name != "__init__.py"]
    for path in paths:
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.Assign) and any(getattr(t, "id", "") == "__all__" for t in node.targets):
                for name in ast.literal_eval(node.value):
                    found.setdefault(name, []).append(path.stem)
    modules = {p.stem for p in paths}
    return {name: mods[0] for name, mods in found.items() if len(mods) == 1 and name not in modules}


def lazy_exports(package: str, init_file: str) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """The module-level ``__getattr__`` and ``__dir__`` (PEP 562) of ``package``, whose ``__init__.py`` is
    ``init_file``; ``__all__`` is served by ``__getattr__`` too."""
    folder = str(Path(init_file).parent)

    def __getattr__(name: str) -> Any:
        names = public_names(folder)
        if name == "__all__":
            return list(names)
        if name not in names:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(import_module(f"{package}.{names[name]}"), name)

    def __dir__() -> list[str]:
        return sorted(public_names(folder))

    return __getattr__, __dir__
