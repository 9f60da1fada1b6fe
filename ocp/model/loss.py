"""The loss of ``docs/model.md``, in per unit, written once for every backend.

``l_t = alpha_nom (v_dc/v_ref - 1)^2 + alpha_v b(v_dc/v_ref) + alpha_i b(|i_g|/i_max)``
with ``b(x) = relu(x - x_max)^2 + relu(x_min - x)^2``, the band
``[1 - band, 1 + band]`` for ``v_dc`` and ``[0, 1]`` for ``|i_g|``. The
episode loss is the mean of ``l_t`` over steps 1..T (the states the
controller acts on; ``eta_0`` is given).
"""

from __future__ import annotations

from typing import Any

from .backends import Ops
from .params import Config

__all__ = ["barrier", "stage_terms", "stage_loss"]


def barrier(ops: Ops, x: Any, lo: float, hi: float) -> Any:
    """Squared-ReLU barrier ``relu(x - hi)^2 + relu(lo - x)^2``."""
    above = ops.fmax(x - hi, 0.0)
    below = ops.fmax(lo - x, 0.0)
    return above * above + below * below


def stage_terms(v_dc: Any, i_norm: Any, cfg: Config, ops: Ops) -> tuple[Any, Any, Any]:
    """Weighted terms ``(nominal, v_dc barrier, |i_g| barrier)`` at one step."""
    p, w = cfg.drive, cfg.loss
    v = v_dc / p.v_ref
    nom = w.alpha_nom * (v - 1.0) ** 2
    bv = w.alpha_v * barrier(ops, v, 1.0 - p.band, 1.0 + p.band)
    bi = w.alpha_i * barrier(ops, i_norm / p.i_max, 0.0, 1.0)
    return nom, bv, bi


def stage_loss(v_dc: Any, i_norm: Any, cfg: Config, ops: Ops) -> Any:
    """``l_t``, the sum of :func:`stage_terms`."""
    nom, bv, bi = stage_terms(v_dc, i_norm, cfg, ops)
    return nom + bv + bi
