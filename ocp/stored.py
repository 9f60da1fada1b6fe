"""Reading back stored results: a damaged file is named in a warning and treated as absent, so that
the caller recomputes it.

Results are written atomically (:mod:`ocp.atomic`), but a disk error, a copy cut short or a hand
edit can still damage them; every cache and run folder reads through these checks.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["damaged", "read_record", "npz_problem"]


def damaged(path: str | Path, why: str) -> None:
    """Warn on stderr that ``path`` is damaged and is recomputed."""
    print(f"warning: {path} is damaged ({why}); recomputing it", file=sys.stderr)


def read_record(path: str | Path, required: tuple[str, ...] = ()) -> dict[str, Any] | None:
    """The JSON object at ``path``; None when it is absent, or (with a warning) when it is not valid
    JSON, not an object, or lacks a key of ``required``."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    try:
        record = json.loads(text)
    except ValueError as exc:
        damaged(path, f"not valid JSON: {exc}")
        return None
    if not isinstance(record, dict):
        damaged(path, "not a JSON object")
        return None
    missing = [k for k in required if k not in record]
    if missing:
        damaged(path, f"no {', '.join(missing)}")
        return None
    return record


def npz_problem(path: str | Path, keys: tuple[str, ...] = ()) -> str | None:
    """Why the ``.npz`` at ``path`` cannot be used (missing, unreadable, lacking an array of ``keys``),
    or None when every array in it reads back (decompressing checks the zip's CRCs)."""
    try:
        with np.load(path) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                return f"without the arrays {', '.join(missing)}"
            for k in z.files:
                z[k]
    except FileNotFoundError:
        return "missing"
    except Exception as exc:  # noqa: BLE001 - BadZipFile, zlib.error, EOFError, ValueError, OSError, ...
        return f"unreadable: {type(exc).__name__}: {exc}"
    return None
