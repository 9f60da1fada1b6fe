"""The few primitive operations the equations need, for each numeric backend.

The drive equations (:mod:`ocp.model.plant`, :mod:`ocp.model.pi_cascade`) are written once
against an :class:`Ops` and evaluated on CasADi SX/MX, torch tensors or numpy
arrays. Only ``sqrt``, ``fmin`` and ``fmax`` differ between backends; every
clamp, norm and saturation is built from them in :mod:`ocp.model.pi_cascade`, so the
paths agree to rounding.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

__all__ = ["Ops", "CASADI", "NUMPY", "TORCH", "TINY"]

#: floor under a squared norm before the square root: keeps the gradient finite at 0
#: (also in float32) and changes no value above 1e-15.
TINY = 1e-30


@dataclass(frozen=True)
class Ops:
    """Backend primitives: elementwise ``sqrt``, ``fmin``, ``fmax`` (either argument may be a float)."""

    name: str
    sqrt: Callable[[Any], Any]
    fmin: Callable[[Any, Any], Any]
    fmax: Callable[[Any, Any], Any]


def _casadi() -> Ops:
    import casadi as ca

    return Ops("casadi", ca.sqrt, ca.fmin, ca.fmax)


def _torch() -> Ops:
    import torch

    def elementwise(both: Callable[[Any, Any], Any], bound: str) -> Callable[[Any, Any], Any]:
        """``both(a, b)`` of two tensors; ``torch.clamp(t, **{bound: x})`` of a tensor and a number."""
        def f(a: Any, b: Any) -> Any:
            if not isinstance(a, torch.Tensor):
                a, b = b, a
            if not isinstance(b, torch.Tensor):
                return torch.clamp(a, **{bound: b})
            return both(a, b)
        return f

    return Ops("torch", torch.sqrt, elementwise(torch.minimum, "max"), elementwise(torch.maximum, "min"))


CASADI = _casadi()
NUMPY = Ops("numpy", np.sqrt, np.minimum, np.maximum)
try:
    TORCH: Ops | None = _torch()
except ImportError:  # torch is a dependency, but the benchmark itself runs without it
    TORCH = None
