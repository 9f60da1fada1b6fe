"""Atomic file writes: a result is either absent or whole, never half-written."""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Callable

__all__ = ["atomic_write"]


def atomic_write(path: str | Path, write: Callable[[Path], object]) -> Path:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it onto ``path``.

    The temporary name keeps the suffix, so writers that pick a format from it
    (``np.savez``, ``savefig``) behave as on ``path``; the rename is atomic on
    one file system, so a killed run leaves no partial result.

    Raises
    ------
    OSError
        when the folder cannot be created or the write fails (disk full, file too large, read-only,
        ...): with ``filename`` = ``path`` and ``strerror`` the cause; the temporary file is removed.
    """
    path = Path(path)
    tmp: Path | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        # a new name per call (not mkstemp: the result keeps the permissions of a file created by open)
        tmp = path.with_name(f".{path.stem}.{os.getpid()}-{secrets.token_hex(4)}.tmp{path.suffix}")
        write(tmp)
        tmp.replace(path)
        tmp = None
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc
    finally:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
    return path
