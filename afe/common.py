"""Options and helpers shared by every subcommand."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from ocp.atomic import atomic_write
from ocp.jsonio import dumps
from ocp.params import Config, load_config

__all__ = ["add_common", "config_from", "print_json", "refuse_overwrite", "save_npz"]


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
