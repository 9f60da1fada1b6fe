"""Options and helpers shared by every subcommand."""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from ocp.atomic import atomic_write
from ocp.jsonio import dumps
from ocp.params import Config, load_config

__all__ = ["add_common", "config_from", "output_dir", "print_json", "refuse_overwrite", "save_npz"]


def add_common(parser: argparse.ArgumentParser, out_default: str | None = None) -> None:
    """``--config FILE``, ``--json``, and ``--out DIR`` / ``--force`` where the command writes files."""
    parser.add_argument("--config", metavar="FILE", help="TOML configuration over the paper preset")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    if out_default is not None:
        parser.add_argument("--out", metavar="DIR", default=out_default, help=f"output folder ({out_default})")
        parser.add_argument("--force", action="store_true", help="overwrite existing output files")


def config_from(args: argparse.Namespace) -> Config:
    return load_config(args.config)


def print_json(data: Any) -> None:
    """Strict JSON on stdout (NaN and infinities as null)."""
    print(dumps(data, indent=2))


def output_dir(path: str | Path, what: str = "--out") -> Path:
    """``path`` as a folder results can be written to, created if missing; checked before the work.

    Raises ValueError saying what is wrong: ``path`` (or a folder above it) is a file, it cannot be
    created, or it is not writable (a probe file is created and removed).
    """
    path = Path(path)
    for p in (path, *path.parents):
        if p.exists() and not p.is_dir():
            raise ValueError(f"{what} {path} cannot be a folder: {p} is a file")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise ValueError(f"{what} {path} is not writable: {exc.strerror or exc}") from None
    return path


def refuse_overwrite(paths: list[Path], force: bool) -> None:
    """Raise FileExistsError naming the first existing path unless ``force``."""
    if force:
        return
    for p in paths:
        if Path(p).exists():
            raise FileExistsError(f"{p} exists; use --force to overwrite or --out to write elsewhere")


def save_npz(path: Path, **arrays: Any) -> Path:
    """Atomic ``np.savez_compressed``."""
    return atomic_write(path, lambda tmp: np.savez_compressed(tmp, **arrays))
