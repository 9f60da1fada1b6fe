"""The drive of paper eq. (1): shaft, DC link and grid filter, forward Euler.

Written once against :class:`ocp.model.backends.Ops`; arguments are scalars of the
backend (CasADi SX, torch tensors of shape ``(batch,)``, numpy arrays).
"""

from __future__ import annotations

from typing import Any

from .params import DriveParams

__all__ = ["plant_step"]


def plant_step(w: Any, v_dc: Any, i_a: Any, i_b: Any, tau_m: Any, m_a: Any, m_b: Any,
               tau_l: Any, v_a: Any, v_b: Any, p: DriveParams) -> tuple[Any, Any, Any, Any]:
    """One step of eq. (1).

    Parameters
    ----------
    w, v_dc, i_a, i_b : shaft speed (rad/s), DC voltage (V), grid current alpha-beta (A)
    tau_m, m_a, m_b : motor torque (N m) and modulation vector (per unit of v_dc)
    tau_l, v_a, v_b : load torque (N m) and grid voltage alpha-beta (V)

    Returns
    -------
    w+, v_dc+, i_a+, i_b+
    """
    h = p.h
    w_next = (1.0 - h * p.D / p.M) * w + (h / p.M) * tau_m - (h / p.M) * tau_l
    v_next = (1.0 - h * p.G / p.C) * v_dc - (h / p.C) * tau_m * w / v_dc + (h / p.C) * (m_a * i_a + m_b * i_b)
    ia_next = (1.0 - h * p.R / p.L) * i_a + (h / p.L) * v_a - (h / p.L) * m_a * v_dc
    ib_next = (1.0 - h * p.R / p.L) * i_b + (h / p.L) * v_b - (h / p.L) * m_b * v_dc
    return w_next, v_next, ia_next, ib_next
