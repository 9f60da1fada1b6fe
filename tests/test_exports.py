"""Every sub-package offers its modules' public names, each the object its module defines, imported on use."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

from ocp.runtime.exports import public_names

PACKAGES = ("ocp.model", "ocp.analysis", "ocp.control", "ocp.control.rti", "ocp.optimal", "ocp.runtime", "compare.run",
            "compare.report")


@pytest.mark.parametrize("name", PACKAGES)
def test_a_package_offers_every_public_name_of_its_modules(name):
    pkg = importlib.import_module(name)
    names = public_names(str(pkg.__path__[0]))
    assert names and sorted(pkg.__all__) == sorted(names) == dir(pkg)
    for export, module in names.items():
        assert getattr(pkg, export) is getattr(importlib.import_module(f"{name}.{module}"), export)
    with pytest.raises(AttributeError, match="has no attribute 'no_such_name'"):
        getattr(pkg, "no_such_name")


def test_a_name_of_two_modules_is_left_to_the_modules():
    """``select`` is both the registry's and the scenario families': the package offers neither."""
    import compare.run

    assert "select" not in compare.run.__all__ and "REGISTRY" in compare.run.__all__


def test_importing_a_package_imports_none_of_its_modules():
    code = "import sys, ocp.control; print(any(m.startswith('ocp.control.') for m in sys.modules))"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"
