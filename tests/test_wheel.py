"""The wheel holds what the registered controllers need: ``pip install .`` runs the same controllers as a checkout.

Built from the files git tracks (what a fresh clone has), without build isolation (no network: the build
backend of ``pyproject.toml`` must be installed). Run by ``.ci/run`` (``-m wheel``).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from compare.run import controllers as registry

pytestmark = pytest.mark.wheel


def _tracked(root: Path) -> list[str]:
    out = subprocess.run(["git", "ls-files", "-z"], cwd=root, capture_output=True, text=True, check=True).stdout
    return [p for p in out.split("\0") if p and (root / p).is_file()]


@pytest.fixture(scope="module")
def wheel_files(tmp_path_factory: pytest.TempPathFactory) -> set[str]:
    """The paths inside the wheel built from the tracked files of this checkout."""
    tmp = tmp_path_factory.mktemp("wheel")
    src, dist = tmp / "src", tmp / "dist"
    for rel in _tracked(registry.ROOT):  # a copy: the build writes build/ and *.egg-info into its source
        (src / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(registry.ROOT / rel, src / rel)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w",
                    str(dist), str(src)], check=True)
    (whl,) = dist.glob("*.whl")
    with zipfile.ZipFile(whl) as z:
        return set(z.namelist())


def test_the_wheel_holds_every_file_a_registered_controller_needs_or_depends_on(wheel_files: set[str]) -> None:
    tracked = _tracked(registry.ROOT)
    missing = []
    for c in registry.REGISTRY.values():
        for rel in c.needs:
            if rel not in wheel_files:
                missing.append(f"{rel} (needs of {c.name})")
        for rel in c.depends:  # a folder's every tracked file: the run key of an install is a checkout's
            for f in (t for t in tracked if t == rel or t.startswith(rel.rstrip("/") + "/")):
                if f not in wheel_files:
                    missing.append(f"{f} (depends of {c.name})")
    assert not missing, ("the wheel lacks " + ", ".join(missing)
                         + "; add them to [tool.setuptools.package-data] in pyproject.toml")
    assert any(c.needs for c in registry.REGISTRY.values())  # the check above had files to look for
