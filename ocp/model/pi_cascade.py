"""The base controller of ``docs/model.md``: speed, DC-link and dq-current PI cascade.

Written once against :class:`ocp.model.backends.Ops`; every argument is a backend
scalar (CasADi SX, torch ``(batch,)`` tensor or numpy array). The choices where
the paper leaves room:

- the speed PI uses the updated integrator ``xi_w+`` (as the model writes it);
  the current PI and ``P* = i_dc v_ref`` use the values at step t;
- ``P_max/|w|`` uses ``max(|w|, w_eps)`` so that a standstill gives no 0/0;
- norms are ``sqrt(max(x^2 + y^2, TINY))`` and the norm limits are written
  ``x * lim / max(|x|, lim)``: exact above ``1e-15`` and with finite gradients
  at 0, on every backend alike.

Load-power feedforward (``controller.K_ff``, 0 in the paper preset). The
paper's incremental DC PI already carries the load current
``i_ff = tau_m w / v_dc``: ``i_dc`` integrates the increments of its filtered
value ``i_f``, which is the same as adding ``i_f`` to a positional PI whose
integrator is clamped so that the sum stays within ``+-i_dc,max`` (clamping
anti-windup on the sum). What that path lacks is the *present* load power: it
reaches ``P*`` through the 450 Hz filter and one step late, while the torque
limit ``P_max/|w|`` moves ``tau_m`` with ``|v_g|`` at every step of an
unbalanced fault. With ``K_ff > 0`` the DC-current reference of step t is
``i_dc + K_ff (i_ff,t - i_f,t)``, limited to ``+-i_dc,max,t`` (the present
grid capability), so ``P* = v_ref`` times that: ``K_ff = 1`` feeds the load
power of step t in full. The term is zero in steady state (the operating
point does not move) and leaves the integrator alone; no further filter is
needed, ``tau_m`` being the torque reference computed at t and ``w`` the
measured speed. With ``K_ff = 0`` the term is not built at all (a Python
branch), so the paper's expression graph is unchanged; a symbolic or tensor
``K_ff`` (a gain being tuned, :mod:`ocp.analysis.pi_optimize`) builds it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from .backends import TINY, Ops
from .params import ControllerParams, DriveParams

__all__ = ["norm2", "clamp", "limit_norm", "CascadeOut", "pi_cascade"]


def norm2(ops: Ops, a: Any, b: Any) -> Any:
    """Euclidean norm of ``(a, b)``, with a finite gradient at the origin."""
    return ops.sqrt(ops.fmax(a * a + b * b, TINY))


def clamp(ops: Ops, x: Any, lo: Any, hi: Any) -> Any:
    """``min(max(x, lo), hi)``."""
    return ops.fmin(ops.fmax(x, lo), hi)


def limit_norm(ops: Ops, a: Any, b: Any, limit: Any) -> tuple[Any, Any, Any]:
    """Scale ``(a, b)`` to norm at most ``limit`` keeping its angle; also return the norm before."""
    n = norm2(ops, a, b)
    k = limit / ops.fmax(n, limit)
    return a * k, b * k, n


def _is_zero(x: Any) -> bool:
    """True for a plain number equal to 0 (a tensor or symbol is a tuned value: not zero)."""
    return isinstance(x, (int, float)) and x == 0


@dataclass(frozen=True)
class CascadeOut:
    """What the cascade computes in one step (all backend scalars)."""

    xi_w: Any
    i_dc: Any
    xi_d: Any
    xi_q: Any
    e_f: Any
    i_f: Any
    tau_m: Any
    m_a: Any
    m_b: Any
    mb_a: Any
    mb_b: Any
    m_norm_raw: Any
    i_ref_a: Any
    i_ref_b: Any
    p_ref: Any
    v_norm: Any
    p_max: Any


def pi_cascade(eta: list[Any], u: list[Any], d: list[Any], p: DriveParams, c: ControllerParams,
               ops: Ops) -> CascadeOut:
    """Evaluate the cascade at step t.

    Parameters
    ----------
    eta : ``[w, v_dc, i_a, i_b, xi_w, i_dc, xi_d, xi_q, e_f, i_f]`` at step t
    u : rPB offset ``[u_a, u_b]`` added to the base modulation before saturation
    d : ``[tau_l, v_a, v_b]`` (N m, V, V); tau_l is not used by the controller

    Returns
    -------
    CascadeOut with the controller states at t+1, the actuation ``tau_m``,
    ``m_g`` (after saturation), ``m_b + u`` before it, and the references.
    """
    w, v_dc, i_a, i_b, xi_w, i_dc, xi_d, xi_q, e_f, i_f = eta
    _, v_a, v_b = d
    h = p.h

    v_norm = norm2(ops, v_a, v_b)
    p_max = c.p_max_factor * v_norm * p.i_max

    # speed PI with the torque limit tied to the grid voltage
    e_w = w - p.w_ref
    xi_w_next = clamp(ops, xi_w + h * e_w, -p.tau_max, p.tau_max)
    abs_w = ops.sqrt(w * w)
    tau_lim = ops.fmin(p_max / ops.fmax(abs_w, c.w_eps), c.torque_limit_factor * p.tau_max)
    tau_m = clamp(ops, -c.K_Pw * e_w - c.K_Iw * xi_w_next, -tau_lim, tau_lim)

    # DC-link PI, incremental form, filtered error and filtered feed-forward
    e = v_dc - p.v_ref
    de_f = c.w_e * (e - e_f)
    e_f_next = e_f + h * de_f
    i_ff = tau_m * w / v_dc
    di_f = c.w_f * (i_ff - i_f)
    i_f_next = i_f + h * di_f
    i_dc_max = clamp(ops, p_max / v_dc, 0.0, c.i_dc_cap_factor * p.i_max)
    i_dc_next = clamp(ops, i_dc + h * (c.K_Pv * de_f + c.K_Iv * e_f + di_f), -i_dc_max, i_dc_max)

    # current reference from P* and Q*, norm-limited to i_max
    if not _is_zero(c.K_ff):
        # load-power feedforward of step t, limited to the present grid capability (module docstring)
        p_ref = clamp(ops, i_dc + c.K_ff * (i_ff - i_f), -i_dc_max, i_dc_max) * p.v_ref
    else:
        p_ref = i_dc * p.v_ref
    v2 = ops.fmax(v_a * v_a + v_b * v_b, 1.0)
    ir_a = (p_ref * v_a + p.Q_ref * v_b) / v2
    ir_b = (p_ref * v_b - p.Q_ref * v_a) / v2
    ir_a, ir_b, _ = limit_norm(ops, ir_a, ir_b, p.i_max)

    # current PI in the dq frame of v_g: R_t = [[cos, -sin], [sin, cos]]
    cos_t = v_a / ops.fmax(v_norm, 1.0)
    sin_t = v_b / ops.fmax(v_norm, 1.0)
    e_a = i_a - ir_a
    e_b = i_b - ir_b
    xi_d_next = clamp(ops, xi_d + h * (cos_t * e_a + sin_t * e_b), -c.xi_i_max, c.xi_i_max)
    xi_q_next = clamp(ops, xi_q + h * (-sin_t * e_a + cos_t * e_b), -c.xi_i_max, c.xi_i_max)
    vc_a = -c.K_Pi * e_a - c.K_Ii * (cos_t * xi_d - sin_t * xi_q) + v_a - p.R * ir_a - c.R_a * i_a
    vc_b = -c.K_Pi * e_b - c.K_Ii * (sin_t * xi_d + cos_t * xi_q) + v_b - p.R * ir_b - c.R_a * i_b
    mb_a = vc_a / v_dc
    mb_b = vc_b / v_dc

    # interconnection with rPB (paper Section 3.4): offset before the saturation
    m_a, m_b, m_raw = limit_norm(ops, mb_a + u[0], mb_b + u[1], p.m_max)
    return CascadeOut(xi_w_next, i_dc_next, xi_d_next, xi_q_next, e_f_next, i_f_next, tau_m, m_a, m_b,
                      mb_a, mb_b, m_raw, ir_a, ir_b, p_ref, v_norm, p_max)
