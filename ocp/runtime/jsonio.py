"""JSON written one way everywhere: standard JSON only, NaN and infinities as ``null``.

``json.dumps`` writes ``NaN`` and ``Infinity`` by default, which strict parsers (and JSON itself)
reject; every JSON file and ``--json`` output of the project goes through :func:`dumps`.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

__all__ = ["jsonable", "dumps"]


def jsonable(x: Any) -> Any:
    """``x`` with numpy arrays and scalars as Python values, tuples as lists, keys as strings and
    non-finite floats as None."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def dumps(x: Any, **kwargs: Any) -> str:
    """Strict JSON text of :func:`jsonable` (``x``); ``kwargs`` go to :func:`json.dumps` (e.g. ``indent``)."""
    return json.dumps(jsonable(x), allow_nan=False, **kwargs)
