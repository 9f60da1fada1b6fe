"""The offline optimal-control problem of one fault, as one Ipopt NLP built once per horizon.

The OCP of the issue: minimise the loss of ``docs/model.md`` over the rPB offsets ``u_0..u_{T-1}``
subject to its closed loop (plant and PI cascade), from ``eta_0`` under a known disturbance
``d_0..d_{T-1}``. Both formulations below are multiple shooting, take ``eta_0``
and ``d`` as NLP *parameters* (one solver per horizon serves every fault), run
Ipopt with the exact Hessian (CasADi AD of the expanded SX graph) and its default
linear solver (MUMPS in the PyPI wheel), start from the base-controller rollout,
and interleave the variables per step so that the KKT matrix is banded.

Barriers (both formulations)
----------------------------
``b(x) = relu(x - hi)^2 + relu(lo - x)^2`` becomes slacks ``s >= 0`` with
``v + s_lo >= 1 - band``, ``v - s_hi <= 1 + band``, ``|i|/i_max - s_i <= 1`` and
cost ``alpha (s^2)``: exact and smooth (at the optimum ``s = relu(.)``).
Interior-point slacks end slightly above ``relu(.)``, so the reported NLP cost
is :func:`exact_cost` of the NLP's state trajectory, not Ipopt's objective.

``formulation = "plant"`` (default): exact, in the modulation vector
-------------------------------------------------------------------
Three facts of the closed loop of ``docs/model.md`` make the OCP over an *unrestricted* ``u``
(the paper: "the interconnection between the rPB output and the base system is
unrestricted") equivalent to a small smooth NLP:

1. ``u`` acts only through ``m_g = sat(m_b + u)``, and ``u -> m_g`` maps onto the
   whole disk ``|m_g| <= m_max`` (``u = m - m_b`` reaches any ``m`` in it);
2. the controller states influence the plant only through ``m_b``, which ``u``
   cancels, so the plant sees ``m_g`` alone;
3. the shaft loop (``w``, ``xi_w``, ``tau_m``) does not depend on ``u`` (``tau_m``
   is a function of ``w``, ``xi_w`` and ``|v_g|``), so ``w_t`` and ``tau_m,t`` are
   those of the base rollout.

So the NLP is over ``m_t`` and the electrical states ``x = [v_dc, i_a, i_b]``::

    w_t = [m_t (2), x_{t+1} / scale (3), s_{t+1} (3)]
    x_{t+1} = plant_step(w_t^base, x_t, tau_m,t^base, m_t, d_t)     (ocp.model.plant, exact)
    |m_t|^2 <= m_max^2

with no clamp and no approximation (the plant is bilinear). The optimal ``u`` is
then ``u_t = m_t - m_b,t`` with ``m_b`` of the controller run along the optimal
state trajectory (:func:`_controller_along`); replaying it on the closed loop
reproduces the trajectory while the cascade's integrators are off their clamps (the
PI cascade corrects the round-off that an open-loop replay of ``m`` would amplify:
the DC link with a constant-power load is open-loop unstable). After a deep fault
they stay wound up, and the replay leaves the NLP's trajectory exponentially (about
e-fold per 110 steps on the test profile): :func:`ocp.optimal.bounds.fault_windows`. ``ocp.u_max`` is not used, ``ocp.smoothing`` only for the
cascade states below.
With ``cascade=True`` the cascade's own states ``c = [i_dc, xi_d, xi_q, e_f, i_f]``
are carried as variables (clamps smoothed as below; they do not act on the plant),
so that ``u = m - m_b(c)`` is known inside the NLP and the objective can add
``u_weight |u_t|^2`` per step (the NMPC, ``mpc.u_weight``). They cost Ipopt iterations
(45-200 instead of 17 on the training set's 2000-step faults: the smoothed clamps are
nearly kinked recursions that Newton's method converges slowly; 300+ on the full
10 000-step test profile, 130 000 variables, where 10 min of Ipopt did not converge), so
the bounds (:mod:`ocp.optimal.bounds`) use ``cascade=False`` on windows, each solved from the
exact replay's state at its start (:func:`ocp.optimal.bounds.fault_windows`).

``formulation = "closed_loop"``: smoothed closed loop in ``u``, with ``|u| <= u_max``
----------------------------------------------------------------------------------
The closed loop itself, ``z_{t+1} = F_s(eta_t, u_t, d_t) / scale`` over all ten
states, ``|u_t components| <= ocp.u_max``. ``F_s`` is :func:`ocp.model.closed_loop.step`
evaluated with an :class:`~ocp.model.backends.Ops` whose ``fmin``/``fmax`` are smooth
(:func:`smooth_ops`): the equations are not written twice. The smoothing is
relative (the clamped quantities range from 0.7 to 4.7e4)::

    max_s(a, b) = (a + b + sqrt((a - b)^2 + s^2 (a^2 + b^2))) / 2,   s = ocp.smoothing

which over-estimates ``max`` by at most ``s/(2 sqrt 2) max(|a|,|b|)`` at the kink
and ``~s^2 max(|a|,|b|)^2 / (4 |a - b|)`` away from it. The saturation region is
excluded by ``|m_b + u| <= m_max`` (no reachable ``m_g`` is lost, fact 1, while
the box on ``u`` is representable); without it Ipopt wanders on the flat
saturated region (250+ iterations on 400 steps, 50-100 with it). Replaying on
the exact model gives the *smoothing gap*. It is 10-30x slower than ``plant``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np

from ocp.model.backends import CASADI, NUMPY, Ops
from ocp.model.closed_loop import I_A, I_B, K_M, K_MB, K_MRAW, K_TAU, i_g_norm, simulate, step
from ocp.runtime.executor import interrupt_guard
from ocp.model.loss import stage_loss
from ocp.model.params import Config
from ocp.model.per_unit import state_scale
from ocp.model.plant import plant_step

__all__ = ["smooth_ops", "exact_cost", "OcpSolution", "PlantNlp", "ClosedLoopNlp", "build_nlp"]

NX = 10
_INF = math.inf


def smooth_ops(smoothing: float) -> Ops:
    """CasADi :class:`Ops` whose ``fmin``/``fmax`` are the relative smooth approximations above.

    Parameters
    ----------
    smoothing : relative smoothing ``s`` > 0 (``ocp.smoothing``)
    """
    if not smoothing > 0:
        raise ValueError(f"smoothing = {smoothing!r} is invalid: must be > 0")
    s2 = smoothing * smoothing

    def root(a: Any, b: Any) -> Any:
        return ca.sqrt((a - b) ** 2 + s2 * (a * a + b * b))

    return Ops("casadi-smooth", ca.sqrt, lambda a, b: 0.5 * (a + b - root(a, b)),
               lambda a, b: 0.5 * (a + b + root(a, b)))


def exact_cost(eta: np.ndarray, cfg: Config) -> float:
    """The loss of ``docs/model.md`` (mean over steps 1..T, exact barriers) of a state trajectory ``eta`` (T+1, 10)."""
    return float(np.mean(stage_loss(eta[1:, 1], i_g_norm(eta[1:]), cfg, NUMPY)))


def _slacks(v: Any, i_pu: Any, band: float) -> np.ndarray:
    """(T, 3) optimal slacks ``relu`` of the barriers, for initial guesses."""
    return np.column_stack([np.maximum(1.0 - band - v, 0.0), np.maximum(v - 1.0 - band, 0.0),
                            np.maximum(i_pu - 1.0, 0.0)])


def _barrier_rows(v: Any, i_pu: Any, s: Any, cfg: Config) -> tuple[Any, Any]:
    """Barrier constraints ``[v + s_lo, v - s_hi, i - s_i]`` and the stage cost with slacks."""
    wt = cfg.loss
    g = ca.vertcat(v + s[0], v - s[1], i_pu - s[2])
    loss = wt.alpha_nom * (v - 1.0) ** 2 + wt.alpha_v * (s[0] ** 2 + s[1] ** 2) + wt.alpha_i * s[2] ** 2
    return g, loss


def _ipopt_options(cfg: Config, max_iter: int | None, warm_start: bool) -> dict[str, Any]:
    o = cfg.ocp
    ipopt = {"print_level": 0, "sb": "yes", "tol": o.tol, "mu_strategy": "adaptive",
             "max_iter": max_iter if max_iter is not None else o.max_iter}
    if warm_start:
        ipopt.update({"warm_start_init_point": "yes", "warm_start_bound_push": 1e-9,
                      "warm_start_mult_bound_push": 1e-9, "mu_init": 1e-6})
    return {"expand": True, "print_time": False, "ipopt": ipopt}


@dataclass
class OcpSolution:
    """Result of one NLP solve.

    Attributes
    ----------
    u : (T, 2) optimal offset
    eta : (T+1, 10) the NLP's closed-loop state trajectory
    cost : :func:`exact_cost` of ``eta`` (the NLP's own loss)
    objective : Ipopt's objective (slacks included; a sum over steps for ``plant``)
    status, success, iterations : Ipopt ``return_status``, ``success``, ``iter_count``
    solve_time : wall time of the solver call, s
    x, lam_x, lam_g : primal and dual vectors, for warm starts
    """

    u: np.ndarray
    eta: np.ndarray
    cost: float
    objective: float
    status: str
    success: bool
    iterations: int
    solve_time: float
    x: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray


@dataclass(frozen=True)
class _Solver:
    """An Ipopt solver with its bounds; :meth:`call` runs it and collects the stats."""

    solver: ca.Function
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray

    def call(self, x0: np.ndarray, p: np.ndarray, lam_x0: np.ndarray | None = None,
             lam_g0: np.ndarray | None = None) -> tuple[dict[str, Any], dict[str, Any], float]:
        args: dict[str, Any] = dict(x0=np.clip(x0, self.lbx, self.ubx), p=p, lbx=self.lbx, ubx=self.ubx,
                                    lbg=self.lbg, ubg=self.ubg)
        if lam_x0 is not None:
            args.update(lam_x0=lam_x0, lam_g0=lam_g0)
        t0 = time.perf_counter()
        with interrupt_guard():  # Ipopt turns Ctrl-C into NonIpopt_Exception_Thrown: never a result
            sol = self.solver(**args)
        return sol, self.solver.stats(), time.perf_counter() - t0


def _solution(sol: dict[str, Any], stats: dict[str, Any], elapsed: float, u: np.ndarray, eta: np.ndarray,
              cfg: Config) -> OcpSolution:
    return OcpSolution(u=u, eta=eta, cost=exact_cost(eta, cfg), objective=float(sol["f"]),
                       status=str(stats["return_status"]), success=bool(stats["success"]),
                       iterations=int(stats.get("iter_count", -1)), solve_time=elapsed,
                       x=np.asarray(sol["x"]).ravel(), lam_x=np.asarray(sol["lam_x"]).ravel(),
                       lam_g=np.asarray(sol["lam_g"]).ravel())


def _check_inputs(eta0: np.ndarray, d: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    eta0 = np.asarray(eta0, dtype=float).reshape(NX)
    d = np.asarray(d, dtype=float)
    if d.shape != (steps, 3):
        raise ValueError(f"d must have shape ({steps}, 3), got {d.shape}")
    return eta0, d


# ----------------------------------------------------------------------------- plant formulation

#: plant NLP: variables per step [m (2), x/scale (3), s (3)] and, with the cascade, [c/scale (5)];
#: parameters per step [w, xi_w, tau_m, tau_l, v_a, v_b]
_PX, _PC, _PQ = 8, 5, 6
#: indices in eta of the controller states the plant NLP carries (xi_w is u-independent: a parameter)
_CTRL = slice(5, 10)
#: the electrical states [v_dc, i_a, i_b] in eta
_ELEC = slice(1, 4)


@lru_cache(maxsize=16)
def _controller_along(cfg: Config, steps: int) -> ca.Function:
    """``along(eta0, plant[4, T], m[2, T], d[3, T]) -> (eta[10, T], u[2, T])``: the cascade along a plant trajectory.

    At each step the controller runs on the given plant states ``[w, v_dc, i_a, i_b]``
    and ``u_t = m_t - m_b,t``; ``eta`` holds the states at steps 1..T.
    """
    eta = ca.SX.sym("eta", NX)
    plant_next = ca.SX.sym("plant_next", 4)
    m = ca.SX.sym("m", 2)
    d = ca.SX.sym("d", 3)
    e, dd = [eta[i] for i in range(NX)], [d[0], d[1], d[2]]
    _, sig = step(e, [0.0, 0.0], dd, cfg, CASADI)
    u = ca.vertcat(m[0] - sig[K_MB], m[1] - sig[K_MB + 1])
    nxt, _ = step(e, [u[0], u[1]], dd, cfg, CASADI)
    eta_next = ca.vertcat(plant_next, *nxt[4:])
    f = ca.Function("forced", [eta, plant_next, m, d], [eta_next, u])
    return f.mapaccum("along", steps, [0], [0])


@dataclass(frozen=True)
class PlantNlp:
    """Exact NLP in ``m_g`` of a ``steps``-long horizon (see the module docstring).

    Attributes
    ----------
    u_weight : weight of the ``|u|^2`` regularisation in the objective (per unit, per step);
        0 without the cascade
    cascade : whether the cascade states are variables (``u`` known in the NLP: the ``u_weight``
        term and the hand-over constraint)
    """

    cfg: Config
    steps: int
    ipopt: _Solver
    build_time: float
    u_weight: float
    cascade: bool

    @property
    def width(self) -> int:
        """Variables per step."""
        return _PX + (_PC if self.cascade else 0)

    def parameters(self, eta0: np.ndarray, w: np.ndarray, xi_w: np.ndarray, tau_m: np.ndarray,
                   d: np.ndarray) -> np.ndarray:
        """NLP parameters.

        Parameters
        ----------
        eta0 : (10,) state at the start of the horizon (its ``v_dc``, ``i_g`` and controller states are used)
        w, xi_w, tau_m : (T,) shaft speed (rad/s), speed integrator and motor torque (N m) at steps 0..T-1,
            which ``u`` cannot change (those of the base rollout)
        d : (T, 3) disturbance
        """
        eta0 = np.asarray(eta0, dtype=float).reshape(NX)
        z0 = [eta0[1:4] / self._scale()] + ([eta0[_CTRL] / self._ctrl_scale()] if self.cascade else [])
        return np.concatenate(z0 + [np.column_stack([w, xi_w, tau_m, d]).ravel()])

    def pack(self, m: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """Primal vector from ``m`` (T, 2) and the states ``eta`` (T, 10) at steps 1..T."""
        p = self.cfg.drive
        x = eta[:, 1:4]
        s = _slacks(x[:, 0] / p.v_ref, i_g_norm(eta) / p.i_max, p.band)
        cols = [m, x / self._scale(), s] + ([eta[:, _CTRL] / self._ctrl_scale()] if self.cascade else [])
        return np.hstack(cols).ravel()

    def unpack(self, xv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``m`` (T, 2) and electrical states ``[v_dc, i_a, i_b]`` (T, 3) at steps 1..T from a primal vector."""
        w = np.asarray(xv, dtype=float).reshape(self.steps, self.width)
        return w[:, :2].copy(), w[:, 2:5] * self._scale()

    def _scale(self) -> np.ndarray:
        return state_scale(self.cfg)[_ELEC]

    def _ctrl_scale(self) -> np.ndarray:
        return state_scale(self.cfg)[_CTRL]

    def solve(self, eta0: np.ndarray, d: np.ndarray, guess: tuple[np.ndarray, np.ndarray] | None = None,
              base: dict[str, np.ndarray] | None = None) -> OcpSolution:
        """Bound from ``eta0`` (10,) under ``d`` (T, 3); failures are in ``status``.

        ``guess``: the initial point as ``(m (T, 2), eta (T, 10) at steps 1..T)``, e.g. a
        controller's trajectory (``m`` its signals ``m_a, m_b``); default ``base``. ``base``: a
        closed-loop trajectory over these steps (``eta`` (T+1, 10), ``signals`` (T, n)) whose shaft
        states ``w``, ``xi_w`` and torque ``tau_m`` are used (``u`` does not change them); default
        the base rollout from ``eta0``, which diverges from a wound-up cascade after a deep fault.
        """
        eta0, d = _check_inputs(eta0, d, self.steps)
        base = simulate(self.cfg, eta0, d) if base is None else base
        be = base["eta"]
        m0, e0 = guess if guess is not None else (base["signals"][:, K_M:K_M + 2], be[1:])
        sol, stats, elapsed = self.ipopt.call(self.pack(m0, e0), self.parameters(
            eta0, be[:-1, 0], be[:-1, 4], base["signals"][:, K_TAU], d))
        m, x = self.unpack(np.asarray(sol["x"]).ravel())
        plant = np.column_stack([be[1:, 0], x])
        eta, u = _controller_along(self.cfg, self.steps)(eta0, plant.T, m.T, d.T)
        eta = np.vstack([eta0, np.asarray(eta).T])
        return _solution(sol, stats, elapsed, np.asarray(u).T, eta, self.cfg)


def _build_plant(cfg: Config, steps: int, max_iter: int | None, warm_start: bool, u_weight: float,
                 cascade: bool) -> PlantNlp:
    t0 = time.perf_counter()
    p = cfg.drive
    scale = ca.DM(state_scale(cfg)[_ELEC])
    nc = _PC if cascade else 0
    z = ca.SX.sym("z", 3 + nc)  # [x/scale (3), c/scale (nc)] at step t
    w = ca.SX.sym("w", _PX + nc)
    q = ca.SX.sym("q", _PQ)
    m, xn, s = w[:2], w[2:5], w[5:8]
    xs = z[:3] * scale
    _, v_next, ia_next, ib_next = plant_step(q[0], xs[0], xs[1], xs[2], q[2], m[0], m[1], q[3], q[4], q[5], p)
    g_dyn = (ca.vertcat(v_next, ia_next, ib_next) - xn * scale) / scale
    g_bar, loss = _barrier_rows(xn[0], ca.sqrt(xn[1] ** 2 + xn[2] ** 2), s, cfg)
    g_norm = (m[0] ** 2 + m[1] ** 2) / p.m_max ** 2
    lbg = [0.0] * 3 + [1.0 - p.band, -_INF, -_INF, -_INF]
    ubg = [0.0] * 3 + [_INF, 1.0 + p.band, 1.0, 1.0]
    if cascade:
        # the cascade run on the plant trajectory, clamps smoothed: only its m_b enters, through u
        c_scale = ca.DM(state_scale(cfg)[_CTRL])
        cn, cs = w[8:], z[3:] * c_scale
        eta = [q[0], xs[0], xs[1], xs[2], q[1], cs[0], cs[1], cs[2], cs[3], cs[4]]
        nxt, sig = step(eta, [0.0, 0.0], [q[3], q[4], q[5]], cfg, smooth_ops(cfg.ocp.smoothing))
        g_ctrl = (ca.vertcat(*nxt[5:]) - cn * c_scale) / c_scale
        g_u = ca.vertcat(m[0] - sig[K_MB], m[1] - sig[K_MB + 1])
        loss = loss + u_weight * ca.sumsqr(g_u)
        g = ca.vertcat(g_dyn, g_ctrl, g_bar, g_norm, g_u)
        lbg = lbg[:3] + [0.0] * _PC + lbg[3:] + [-_INF, -_INF]
        ubg = ubg[:3] + [0.0] * _PC + ubg[3:] + [_INF, _INF]
    else:
        u_weight = 0.0
        g = ca.vertcat(g_dyn, g_bar, g_norm)
    interval = ca.Function("interval", [z, w, q], [g, loss]).map(steps)
    xv = ca.MX.sym("x", _PX + nc, steps)
    par = ca.MX.sym("p", 3 + nc + _PQ * steps)
    z_next = ca.vertcat(xv[2:5, :], xv[8:, :]) if cascade else xv[2:5, :]
    z_prev = ca.horzcat(par[:3 + nc], z_next[:, :steps - 1]) if steps > 1 else par[:3 + nc]
    gg, ll = interval(z_prev, xv, ca.reshape(par[3 + nc:], _PQ, steps))
    # a sum, not a mean: the slacks' complementarity then ends near 1e-7 instead of 1e-4
    nlp = {"x": ca.vec(xv), "p": par, "f": ca.sum2(ll), "g": ca.vec(gg)}
    solver = ca.nlpsol("ocp_plant", "ipopt", nlp, _ipopt_options(cfg, max_iter, warm_start))
    lbw = [-_INF] * 5 + [0.0] * 3 + [-_INF] * nc
    ipopt = _Solver(solver, np.tile(lbw, steps), np.full((_PX + nc) * steps, _INF), np.tile(lbg, steps),
                    np.tile(ubg, steps))
    return PlantNlp(cfg, steps, ipopt, time.perf_counter() - t0, u_weight, cascade)


# ----------------------------------------------------------------------------- closed-loop formulation

#: closed-loop NLP: variables per step [u (2), z (10), s (3)]
_CW = 2 + NX + 3


@dataclass(frozen=True)
class ClosedLoopNlp:
    """Smoothed closed-loop NLP in ``u`` of a ``steps``-long horizon; parameters ``[eta_0, d (step-major)]``."""

    cfg: Config
    steps: int
    ipopt: _Solver
    build_time: float

    def pack(self, u: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """Primal vector from ``u`` (T, 2) and ``eta`` (T+1, 10); slacks at their optimal values."""
        p = self.cfg.drive
        s = _slacks(eta[1:, 1] / p.v_ref, i_g_norm(eta[1:]) / p.i_max, p.band)
        return np.hstack([u, eta[1:] / state_scale(self.cfg), s]).ravel()

    def solve(self, eta0: np.ndarray, d: np.ndarray,
              guess: tuple[np.ndarray, np.ndarray] | None = None) -> OcpSolution:
        """Bound from ``eta0`` (10,) under ``d`` (T, 3); failures are in ``status``.

        ``guess``: the initial point as ``(u (T, 2), eta (T, 10) at steps 1..T)``; default the base rollout.
        """
        eta0, d = _check_inputs(eta0, d, self.steps)
        if guess is None:
            base = simulate(self.cfg, eta0, d, with_signals=False)
            guess = (base["u"], base["eta"][1:])
        sol, stats, elapsed = self.ipopt.call(self.pack(guess[0], np.vstack([eta0, guess[1]])),
                                              np.concatenate([eta0, d.ravel()]))
        w = np.asarray(sol["x"]).reshape(self.steps, _CW)
        eta = np.vstack([eta0, w[:, 2:2 + NX] * state_scale(self.cfg)])
        return _solution(sol, stats, elapsed, w[:, :2].copy(), eta, self.cfg)


def _build_closed_loop(cfg: Config, steps: int, max_iter: int | None, warm_start: bool) -> ClosedLoopNlp:
    t0 = time.perf_counter()
    p = cfg.drive
    sc = ca.DM(state_scale(cfg))
    z_prev = ca.SX.sym("z_prev", NX)
    w = ca.SX.sym("w", _CW)
    d = ca.SX.sym("d", 3)
    u, z_next, s = w[:2], w[2:2 + NX], w[2 + NX:]
    eta = z_prev * sc
    nxt, sig = step([eta[i] for i in range(NX)], [u[0], u[1]], [d[0], d[1], d[2]], cfg,
                    smooth_ops(cfg.ocp.smoothing))
    g_dyn = (ca.vertcat(*nxt) - z_next * sc) / sc
    v = z_next[1] * sc[1] / p.v_ref
    i_pu = ca.sqrt(z_next[I_A] ** 2 + z_next[I_B] ** 2) * sc[I_A] / p.i_max
    g_bar, loss = _barrier_rows(v, i_pu, s, cfg)
    g = ca.vertcat(g_dyn, g_bar, sig[K_MRAW] / p.m_max)
    interval = ca.Function("interval", [z_prev, w, d], [g, loss]).map(steps)
    xv = ca.MX.sym("x", _CW, steps)
    par = ca.MX.sym("p", NX + 3 * steps)
    z0 = par[:NX] / sc
    zp = ca.horzcat(z0, xv[2:2 + NX, :steps - 1]) if steps > 1 else z0
    gg, ll = interval(zp, xv, ca.reshape(par[NX:], 3, steps))
    nlp = {"x": ca.vec(xv), "p": par, "f": ca.sum2(ll) / steps, "g": ca.vec(gg)}
    solver = ca.nlpsol("ocp_closed_loop", "ipopt", nlp, _ipopt_options(cfg, max_iter, warm_start))
    o = cfg.ocp
    lbw = [-o.u_max] * 2 + [-_INF] * NX + [0.0] * 3
    ubw = [o.u_max] * 2 + [_INF] * (NX + 3)
    lbg = [0.0] * NX + [1.0 - p.band, -_INF, -_INF, -_INF]
    ubg = [0.0] * NX + [_INF, 1.0 + p.band, 1.0, 1.0]
    ipopt = _Solver(solver, np.tile(lbw, steps), np.tile(ubw, steps), np.tile(lbg, steps), np.tile(ubg, steps))
    return ClosedLoopNlp(cfg, steps, ipopt, time.perf_counter() - t0)


@lru_cache(maxsize=8)
def build_nlp(cfg: Config, steps: int, max_iter: int | None = None, warm_start: bool = False,
              u_weight: float | None = None, cascade: bool = True) -> PlantNlp | ClosedLoopNlp:
    """Build (once per process and arguments) the NLP of ``cfg.ocp.formulation`` for a ``steps``-long horizon.

    Parameters
    ----------
    cfg : model, loss and ``cfg.ocp`` solver settings
    steps : horizon T >= 1
    max_iter : overrides ``cfg.ocp.max_iter`` (the MPC uses ``cfg.mpc.max_iter``)
    warm_start : tell Ipopt to start from the given primal-dual point (MPC)
    u_weight : ``plant`` only: weight of ``|u|^2`` per step (default ``cfg.ocp.u_weight``; the MPC
        passes ``cfg.mpc.u_weight``)
    cascade : ``plant`` only: carry the cascade states, so that ``u`` is known inside the NLP
        (``u_weight``, hand-over). Without them (``u_weight`` unused) the NLP is the plant alone:
        17 Ipopt iterations instead of 45-200 on the 2000-step phase-C faults of the training set
    """
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps = {steps!r} is invalid: must be an integer >= 1")
    if cfg.ocp.formulation == "closed_loop":
        return _build_closed_loop(cfg, steps, max_iter, warm_start)
    return _build_plant(cfg, steps, max_iter, warm_start, cfg.ocp.u_weight if u_weight is None else u_weight,
                        cascade)
