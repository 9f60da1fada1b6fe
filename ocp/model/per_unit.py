"""Per-unit scale of each state of the closed loop (one formula for the OCP, the NMPC and rPB).

The bases are the drive's references and limits: ``w_ref`` (w), ``v_ref``
(v_dc), ``i_max`` (i_a, i_b, i_dc, i_f), ``tau_max / K_Iw`` (the speed
integrator ``xi_w``, the torque it commands), ``xi_i_max`` (the current
integrators, their clamp), and ``band v_ref`` for ``e_f``, the filtered DC
error, which lives inside the v_dc band (125 V in the preset).
"""

from __future__ import annotations

import numpy as np

from .closed_loop import STATES
from .params import Config

__all__ = ["E_F", "state_scale"]

#: index of the filtered DC error ``e_f`` in ``eta``
E_F = STATES.index("e_f")


def state_scale(cfg: Config) -> np.ndarray:
    """(10,) per-unit scale of each state of ``eta`` (order :data:`ocp.model.closed_loop.STATES`), SI units."""
    p, c = cfg.drive, cfg.controller
    return np.array([p.w_ref, p.v_ref, p.i_max, p.i_max, p.tau_max / c.K_Iw, p.i_max, c.xi_i_max, c.xi_i_max,
                     p.band * p.v_ref, p.i_max])
