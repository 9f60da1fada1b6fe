"""Rotations of the alpha-beta plane, and the grid's dq frame (currents along and across ``v_g``).

One formula, ``R(angle) = [[cos, -sin], [sin, cos]]``, for every backend: floats, numpy arrays
(``angle`` may be an array, one angle per row) and CasADi expressions.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

__all__ = ["rotate", "rotate_by", "rotation", "rotate_currents", "sequences"]


def _cos_sin(angle: Any) -> tuple[Any, Any]:
    if np.ndim(angle) == 0:
        return math.cos(angle), math.sin(angle)
    return np.cos(angle), np.sin(angle)


def rotate(a: Any, b: Any, angle: Any) -> tuple[Any, Any]:
    """``R(angle) [a, b]``: the components of a vector rotated by ``angle`` rad.

    Parameters
    ----------
    a, b : the alpha and beta components (floats, arrays of one shape, or CasADi expressions)
    angle : rad, a float or an array broadcasting against ``a`` and ``b``
    """
    return rotate_by(a, b, *_cos_sin(angle))


def rotate_by(a: Any, b: Any, c: Any, s: Any) -> tuple[Any, Any]:
    """``R [a, b]`` for the rotation whose cosine and sine are ``c`` and ``s`` (e.g. a unit vector's components;
    ``(c, -s)`` rotates back): floats, arrays, torch tensors or CasADi expressions alike."""
    return c * a - s * b, s * a + c * b


def rotation(angle: float) -> np.ndarray:
    """(2, 2) matrix ``R(angle)``."""
    c, s = _cos_sin(angle)
    return np.array([[c, -s], [s, c]])


def rotate_currents(eta: np.ndarray | ca.SX | ca.MX, angle: float) -> np.ndarray | ca.SX | ca.MX:
    """A state ``eta`` (..., 10) with its grid-current components (indices 2, 3) rotated by ``angle`` rad."""
    if isinstance(eta, (ca.SX, ca.MX)):
        return ca.vertcat(eta[0:2], *rotate(eta[2], eta[3], angle), eta[4:])
    out = np.array(eta, dtype=float, copy=True)
    out[..., 2], out[..., 3] = rotate(eta[..., 2], eta[..., 3], angle)
    return out


def sequences(v: np.ndarray, delayed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positive and negative sequence of a grid voltage by delayed-signal cancellation.

    With ``delayed`` the voltage a quarter grid period earlier, ``v+ = (v + J delayed) / 2`` and
    ``v- = (v - J delayed) / 2`` (``J`` the rotation by +90 degrees): exact while the voltage's
    shape held for that quarter period. A 5th (negative-sequence) or 7th (positive-sequence)
    harmonic lands in ``v-`` in full.

    Parameters
    ----------
    v, delayed : (..., 2) alpha-beta, V

    Returns
    -------
    (v+, v-), each (..., 2) V
    """
    j_delayed = np.stack([-delayed[..., 1], delayed[..., 0]], axis=-1)
    return 0.5 * (v + j_delayed), 0.5 * (v - j_delayed)
