"""Exact linearisation of the closed loop at the full-load operating point.

The grid voltage rotates in alpha-beta, so the alpha-beta closed loop is
periodic (period ``N = 1/(f h)`` = 80 steps), not time invariant. Two exact
views of the same thing, both with CasADi Jacobians (``ca.jacobian``):

- **dq frame** (:func:`linearize_dq`), used for everything that needs an LTI
  model: the map ``z+ = Rot(-w_g h) F(z, u, d)`` of
  :func:`ocp.model.steady_state.dq_map_function` has the operating point as an
  *equilibrium*, so its Jacobians form a discrete ``StateSpace`` (``dt = h``)
  with transfer functions, margins, Bode and pole-zero plots.
- **Poincare map** (:func:`poincare`), used as a check: the one-period map of
  the alpha-beta loop (``closed_loop.mapaccum(N)``) has the operating point as
  a fixed point; its Jacobian (the monodromy matrix) has the Floquet
  multipliers as eigenvalues. Because the dq map includes the frame rotation
  and the grid angle after N steps is exactly 2 pi, the period map *is* the
  dq map applied N times (conjugated by rotations that are the identity here),
  so the monodromy matrix equals ``A^N`` and the multipliers equal the dq
  eigenvalues to the power N. :func:`floquet_check` measures both.

The equilibrium is found by Newton on the dq map from an analytic guess, not
by simulation, so that unstable gain files can be analysed (and refused).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import control as ct
import numpy as np
from scipy.optimize import linear_sum_assignment

from ocp.model.closed_loop import SIGNALS, closed_loop_function, signals_function
from ocp.model.params import Config
from ocp.model.plant import plant_step
from ocp.model.scenarios import balanced, disturbance
from ocp.model.frames import rotate_currents
from ocp.model.steady_state import analytic_guess, dq_fixed_point, dq_map_function, nominal_disturbance

__all__ = ["DQ_STATES", "DQ_INPUTS", "DQ_OUTPUTS", "Linearization", "equilibrium", "linearize_dq",
           "plant_current_jacobian", "poincare", "floquet_check"]

#: state names in the dq frame (currents and modulation along / across v_g)
DQ_STATES = ("w", "v_dc", "i_d", "i_q", "xi_w", "i_dc", "xi_d", "xi_q", "e_f", "i_f")
#: inputs of the linear model: rPB offset in dq, load torque, grid voltage in dq
DQ_INPUTS = ("u_d", "u_q", "tau_l", "v_d", "v_q")
#: signals of :data:`ocp.model.closed_loop.SIGNALS` kept as outputs, renamed to the dq frame
_SIGNAL_OUTPUTS = {"tau_m": "tau_m", "m_a": "m_d", "m_b": "m_q", "mb_a": "mb_d", "mb_b": "mb_q",
                   "p_ref": "p_ref", "i_ref_a": "i_ref_d", "i_ref_b": "i_ref_q"}
#: outputs: every state, then the signals above
DQ_OUTPUTS = DQ_STATES + tuple(_SIGNAL_OUTPUTS.values())


@dataclass(frozen=True)
class Linearization:
    """The dq-frame closed loop linearised at its equilibrium.

    Attributes
    ----------
    z : (10,) equilibrium (``eta`` at grid angle 0; currents in dq, A)
    d : (3,) nominal disturbance ``[tau_l, V_g, 0]`` (N m, V, V)
    sys : discrete ``StateSpace`` (``dt = h``), inputs :data:`DQ_INPUTS`,
        outputs :data:`DQ_OUTPUTS`, states :data:`DQ_STATES`
    """

    z: np.ndarray
    d: np.ndarray
    sys: ct.StateSpace

    @property
    def A(self) -> np.ndarray:
        """(10, 10) Jacobian of the dq map with respect to the state."""
        return np.asarray(self.sys.A)

    @property
    def eigenvalues(self) -> np.ndarray:
        """(10,) closed-loop eigenvalues, sorted by decreasing modulus."""
        ev = np.linalg.eigvals(self.A)
        return ev[np.argsort(-np.abs(ev), kind="stable")]

    def column(self, name: str) -> np.ndarray:
        """(10,) input column of ``sys.B`` for input ``name``."""
        return np.asarray(self.sys.B)[:, DQ_INPUTS.index(name)]

    def row(self, name: str) -> np.ndarray:
        """(10,) state row of ``sys.C`` for output ``name``."""
        return np.asarray(self.sys.C)[DQ_OUTPUTS.index(name), :]


def equilibrium(cfg: Config) -> np.ndarray:
    """(10,) fixed point of the dq map for the balanced grid and nominal load.

    Newton (:func:`ocp.model.steady_state.dq_fixed_point`) from
    :func:`ocp.model.steady_state.analytic_guess`; for a stable preset it
    is :func:`ocp.model.steady_state.operating_point`, and unlike that it needs no
    settling simulation, so it also exists for unstable gains.

    Raises
    ------
    ValueError
        if Newton does not converge (no equilibrium near the nominal one).
    """
    return dq_fixed_point(cfg, analytic_guess(cfg))


def linearize_dq(cfg: Config, z: np.ndarray | None = None) -> Linearization:
    """Exact Jacobians of the dq map and of the signals at the equilibrium.

    Parameters
    ----------
    cfg : configuration
    z : (10,) linearisation point; :func:`equilibrium` when None

    Returns
    -------
    Linearization with ``sys = ss(A, B, C, D, dt=h)``: ``B`` holds the columns
    for :data:`DQ_INPUTS`, ``C``/``D`` the states and the signals of
    :data:`DQ_OUTPUTS` (signals at step t, so ``D`` is their feedthrough).
    """
    z = equilibrium(cfg) if z is None else np.asarray(z, dtype=float)
    d = nominal_disturbance(cfg)
    zs, us, ds = ca.SX.sym("z", 10), ca.SX.sym("u", 2), ca.SX.sym("d", 3)
    nxt = dq_map_function(cfg)(zs, us, ds)
    # at grid angle 0 the alpha-beta signals are the dq signals
    sig_all = signals_function(cfg)(zs, us, ds)
    sig = ca.vertcat(*[sig_all[SIGNALS.index(k)] for k in _SIGNAL_OUTPUTS])
    inp = ca.vertcat(us, ds)
    jac = ca.Function("dq_jacobians", [zs, us, ds], [ca.jacobian(nxt, zs), ca.jacobian(nxt, inp),
                                            ca.jacobian(sig, zs), ca.jacobian(sig, inp)])
    a, b, cs, ds_ = (np.asarray(m) for m in jac(z, np.zeros(2), d))
    c = np.vstack([np.eye(10), cs])
    dd = np.vstack([np.zeros((10, 5)), ds_])
    sys = ct.ss(a, b, c, dd, cfg.drive.h, inputs=list(DQ_INPUTS), outputs=list(DQ_OUTPUTS),
                states=list(DQ_STATES), name="dq_loop")
    return Linearization(z=z, d=d, sys=sys)


def plant_current_jacobian(cfg: Config, z: np.ndarray) -> np.ndarray:
    """(10, 2) direct part of ``d z+ / d (i_d, i_q)``: through the plant alone.

    The actuation (``tau_m``, ``m_g``) is frozen at its value at ``z``, so
    ``A[:, i_dq]`` minus this is the path through the controller (the
    current PI's measurement); :func:`ocp.analysis.tuning.exact_loops` breaks the
    current loop there. Evaluated with :func:`ocp.model.plant.plant_step` and the
    frame rotation of the dq map, the same equations as the closed loop.
    """
    p = cfg.drive
    d = nominal_disturbance(cfg)
    sig = np.asarray(signals_function(cfg)(z, np.zeros(2), d)).ravel()
    tau_m, m_d, m_q = (float(sig[SIGNALS.index(k)]) for k in ("tau_m", "m_a", "m_b"))
    zs = ca.SX.sym("z", 10)
    nxt = plant_step(zs[0], zs[1], zs[2], zs[3], tau_m, m_d, m_q, d[0], d[1], d[2], p)
    full = rotate_currents(ca.vertcat(*nxt, ca.SX.zeros(6)), -p.w_grid * p.h)
    jac = ca.Function("plant_jacobian", [zs], [ca.jacobian(full, zs[2:4])])
    return np.asarray(jac(z))


def poincare(cfg: Config, z: np.ndarray) -> np.ndarray:
    """(10, 10) monodromy matrix: Jacobian of the one-period alpha-beta map at ``z``.

    ``z`` is the state at grid angle 0 (where alpha-beta and dq coincide);
    the period map is ``closed_loop.mapaccum(N)`` over one period of the
    balanced grid, ``N = cfg.drive.steps_per_period``.
    """
    p = cfg.drive
    n = p.steps_per_period
    d = disturbance(balanced(n), p).T
    eta = ca.MX.sym("eta", 10)
    end = closed_loop_function(cfg).mapaccum("period", n)(eta, ca.DM.zeros(2, n), ca.DM(d))[:, -1]
    jac = ca.Function("monodromy", [eta], [ca.jacobian(end, eta)])
    return np.asarray(jac(z))


def floquet_check(cfg: Config, lin: Linearization) -> dict[str, float | list[float]]:
    """Compare the Floquet multipliers with the dq eigenvalues to the power N.

    Returns
    -------
    dict with ``steps_per_period``, ``multiplier_max_abs`` (largest modulus of
    the multipliers), ``eig_pow_max_abs``, ``eig_match_error`` (largest
    distance between each multiplier and its matched ``lambda^N``, assignment
    by minimum total distance) and ``matrix_error`` (``max |M - A^N|``).
    """
    n = cfg.drive.steps_per_period
    if not math.isclose(n * cfg.drive.h * cfg.drive.f_grid, 1.0, rel_tol=1e-12):
        raise ValueError("one grid period is not a whole number of steps; the Poincare map needs it")
    mono = poincare(cfg, lin.z)
    mult = np.linalg.eigvals(mono)
    pw = lin.eigenvalues ** n
    cost = np.abs(mult[:, None] - pw[None, :])
    rows, cols = linear_sum_assignment(cost)
    return {"steps_per_period": n,
            "multiplier_max_abs": float(np.abs(mult).max()),
            "eig_pow_max_abs": float(np.abs(pw).max()),
            "eig_match_error": float(cost[rows, cols].max()),
            "matrix_error": float(np.abs(mono - np.linalg.matrix_power(lin.A, n)).max()),
            "multipliers_abs": sorted(np.abs(mult).tolist(), reverse=True)}

