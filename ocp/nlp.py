"""The offline optimal-control problem of one fault, as one Ipopt NLP built once per horizon.

Formulation (multiple shooting over the rPB input ``u``)
--------------------------------------------------------
Decision variables, interleaved per step so that the KKT matrix is banded::

    w_t = [u_t (2), z_{t+1} (10), s_{t+1} (3)],   t = 0..T-1

``z = eta / scale`` is the closed-loop state in per unit (:func:`state_scale`),
``s = [s_lo, s_hi, s_i]`` are slacks of the barriers. Parameters: the initial
state ``eta_0`` and the disturbance sequence ``d_0..d_{T-1}``, so one solver
serves every fault of a horizon. The problem is::

    min  (1/T) sum_{t=1..T} alpha_nom (v_t - 1)^2 + alpha_v (s_lo,t^2 + s_hi,t^2) + alpha_i s_i,t^2
    s.t. z_{t+1} = F_s(eta_t, u_t, d_t) / scale                  (exact Euler closed loop, smoothed)
         v_t + s_lo,t >= 1 - band,  v_t - s_hi,t <= 1 + band,  |i_t|/i_max - s_i,t <= 1
         s >= 0,  |u_t components| <= ocp.u_max

with ``v_t = v_dc,t / v_ref``. The slacks make the squared-ReLU barriers of the
spec exact and smooth: at the optimum ``s = relu(.)``, so the NLP cost is the
spec loss of the NLP's own state trajectory, with no approximation.

Smoothing of the dynamics
-------------------------
``F_s`` is :func:`ocp.closed_loop.step` itself, evaluated with an
:class:`~ocp.backends.Ops` whose ``fmin``/``fmax`` are smooth (:func:`smooth_ops`);
the equations are not written a second time. Every clamp, torque limit and
norm saturation of the cascade is built from ``fmin``/``fmax``, so all become
C-infinity. The approximation is relative (scale-free), which matters because
the clamped quantities range from 0.7 (modulation) to 4.7e4 (torque)::

    max_s(a, b) = (a + b + sqrt((a - b)^2 + s^2 (a^2 + b^2))) / 2

with ``s = ocp.smoothing``. It over-estimates ``max`` by at most ``s/(2 sqrt 2)``
of ``max(|a|, |b|)`` at the kink and by ``~s^2 max(|a|,|b|)^2 / (4 |a - b|)`` away
from it (1e-8 relative at the operating point for ``s = 1e-4``). The optimal
``u`` is then replayed on the exact model (:func:`ocp.closed_loop.simulate`)
and both costs are reported: the difference is the *smoothing gap*.

Ipopt runs with the exact Hessian (CasADi AD of the expanded SX graph) and its
default linear solver (MUMPS in the PyPI wheel).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np

from .backends import NUMPY, Ops
from .closed_loop import simulate, step
from .loss import stage_loss
from .params import Config

__all__ = ["smooth_ops", "state_scale", "exact_cost", "OcpNlp", "OcpSolution", "build_nlp", "NU", "NX", "NS", "NW"]

NU, NX, NS = 2, 10, 3
#: variables per shooting interval: u_t, z_{t+1}, s_{t+1}
NW = NU + NX + NS
#: constraints per interval: dynamics (10), v_dc low, v_dc high, |i_g|
NG = NX + 3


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


def state_scale(cfg: Config) -> np.ndarray:
    """(10,) per-unit scale of each state: the NLP works on ``eta / scale`` (Ipopt scales poorly otherwise)."""
    p, c = cfg.drive, cfg.controller
    xi_w = p.tau_max / c.K_Iw
    return np.array([p.w_ref, p.v_ref, p.i_max, p.i_max, xi_w, p.i_max, c.xi_i_max, c.xi_i_max,
                     p.band * p.v_ref, p.i_max])


def _interval_function(cfg: Config) -> ca.Function:
    """``interval(z_prev[10], w[15], d[3]) -> (g[13], l)``: one shooting interval, smoothed, per unit."""
    p, wt = cfg.drive, cfg.loss
    sc = ca.DM(state_scale(cfg))
    z_prev = ca.SX.sym("z_prev", NX)
    w = ca.SX.sym("w", NW)
    d = ca.SX.sym("d", 3)
    u, z_next, s = w[:NU], w[NU:NU + NX], w[NU + NX:]
    eta = z_prev * sc
    nxt, _ = step([eta[i] for i in range(NX)], [u[0], u[1]], [d[0], d[1], d[2]], cfg,
                  smooth_ops(cfg.ocp.smoothing))
    g_dyn = (ca.vertcat(*nxt) - z_next * sc) / sc
    v = z_next[1] * sc[1] / p.v_ref
    i_pu = ca.sqrt(z_next[2] ** 2 + z_next[3] ** 2) * sc[2] / p.i_max
    g = ca.vertcat(g_dyn, v + s[0], v - s[1], i_pu - s[2])
    loss = wt.alpha_nom * (v - 1.0) ** 2 + wt.alpha_v * (s[0] ** 2 + s[1] ** 2) + wt.alpha_i * s[2] ** 2
    return ca.Function("interval", [z_prev, w, d], [g, loss])


@dataclass
class OcpSolution:
    """Result of one NLP solve.

    Attributes
    ----------
    u : (T, 2) optimal offset
    eta : (T+1, 10) the NLP's state trajectory (smoothed model)
    cost : NLP objective (spec loss of ``eta``)
    status : Ipopt ``return_status``
    success : Ipopt ``success``
    iterations : Ipopt iteration count
    solve_time : wall time of the solver call, s
    x, lam_x, lam_g : primal and dual vectors, for warm starts
    """

    u: np.ndarray
    eta: np.ndarray
    cost: float
    status: str
    success: bool
    iterations: int
    solve_time: float
    x: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray


@dataclass(frozen=True)
class OcpNlp:
    """The NLP of a horizon of ``steps``; parameters ``[eta_0 (10), d (3 T, step-major)]``.

    Build with :func:`build_nlp` (cached per configuration, horizon and options).
    """

    cfg: Config
    steps: int
    solver: ca.Function
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    build_time: float

    def pack(self, u: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """Primal vector from ``u`` (T, 2) and ``eta`` (T+1, 10); slacks are set to their optimal values."""
        p = self.cfg.drive
        v = eta[1:, 1] / p.v_ref
        i_pu = np.hypot(eta[1:, 2], eta[1:, 3]) / p.i_max
        s = np.column_stack([np.maximum(1.0 - p.band - v, 0.0), np.maximum(v - 1.0 - p.band, 0.0),
                             np.maximum(i_pu - 1.0, 0.0)])
        w = np.hstack([u, eta[1:] / state_scale(self.cfg), s])
        return np.clip(w.ravel(), self.lbx, self.ubx)

    def unpack(self, x: np.ndarray, eta0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``u`` (T, 2) and ``eta`` (T+1, 10) from a primal vector."""
        w = np.asarray(x, dtype=float).reshape(self.steps, NW)
        eta = np.vstack([eta0, w[:, NU:NU + NX] * state_scale(self.cfg)])
        return w[:, :NU].copy(), eta

    def solve(self, eta0: np.ndarray, d: np.ndarray, x0: np.ndarray | None = None,
              lam_x0: np.ndarray | None = None, lam_g0: np.ndarray | None = None) -> OcpSolution:
        """Solve from ``eta0`` (10,) under ``d`` (T, 3).

        The initial guess is ``x0`` or, when None, the exact rollout of the base
        controller (``u = 0``). Solver failures are returned in ``status``; nothing is raised for them.
        """
        eta0 = np.asarray(eta0, dtype=float).reshape(NX)
        d = np.asarray(d, dtype=float)
        if d.shape != (self.steps, 3):
            raise ValueError(f"d must have shape ({self.steps}, 3), got {d.shape}")
        if x0 is None:
            base = simulate(self.cfg, eta0, d, with_signals=False)
            x0 = self.pack(base["u"], base["eta"])
        args: dict[str, Any] = dict(x0=x0, p=np.concatenate([eta0, d.ravel()]), lbx=self.lbx, ubx=self.ubx,
                                    lbg=self.lbg, ubg=self.ubg)
        if lam_x0 is not None:
            args["lam_x0"] = lam_x0
        if lam_g0 is not None:
            args["lam_g0"] = lam_g0
        t0 = time.perf_counter()
        sol = self.solver(**args)
        elapsed = time.perf_counter() - t0
        stats = self.solver.stats()
        x = np.asarray(sol["x"]).ravel()
        u, eta = self.unpack(x, eta0)
        return OcpSolution(u=u, eta=eta, cost=float(sol["f"]), status=str(stats["return_status"]),
                           success=bool(stats["success"]), iterations=int(stats.get("iter_count", -1)),
                           solve_time=elapsed, x=x, lam_x=np.asarray(sol["lam_x"]).ravel(),
                           lam_g=np.asarray(sol["lam_g"]).ravel())


def exact_cost(eta: np.ndarray, cfg: Config) -> float:
    """Spec loss (mean over steps 1..T) of a state trajectory ``eta`` (T+1, 10), exact barriers."""
    return float(np.mean(stage_loss(eta[1:, 1], np.hypot(eta[1:, 2], eta[1:, 3]), cfg, NUMPY)))


@lru_cache(maxsize=8)
def build_nlp(cfg: Config, steps: int, max_iter: int | None = None, warm_start: bool = False) -> OcpNlp:
    """Build (once per process and arguments) the Ipopt NLP of a ``steps``-long horizon.

    Parameters
    ----------
    cfg : model, loss and ``cfg.ocp`` solver settings (``max_iter``, ``tol``, ``smoothing``, ``u_max``)
    steps : horizon T >= 1
    max_iter : overrides ``cfg.ocp.max_iter`` (the MPC uses its own limit)
    warm_start : tell Ipopt to start from the given primal-dual point (MPC)
    """
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps = {steps!r} is invalid: must be an integer >= 1")
    t0 = time.perf_counter()
    o = cfg.ocp
    interval = _interval_function(cfg).map(steps)
    x = ca.MX.sym("x", NW, steps)
    par = ca.MX.sym("p", NX + 3 * steps)
    eta0 = par[:NX]
    d = ca.reshape(par[NX:], 3, steps)
    z0 = eta0 / ca.DM(state_scale(cfg))
    z_prev = ca.horzcat(z0, x[NU:NU + NX, :steps - 1]) if steps > 1 else z0
    g, loss = interval(z_prev, x, d)
    nlp = {"x": ca.vec(x), "p": par, "f": ca.sum2(loss) / steps, "g": ca.vec(g)}
    opts = {"expand": True, "print_time": False,
            "ipopt": {"print_level": 0, "max_iter": max_iter if max_iter is not None else o.max_iter,
                      "tol": o.tol, "sb": "yes", "mu_strategy": "adaptive"}}
    if warm_start:
        opts["ipopt"].update({"warm_start_init_point": "yes", "warm_start_bound_push": 1e-9,
                              "warm_start_mult_bound_push": 1e-9, "mu_init": 1e-6})
    solver = ca.nlpsol("ocp", "ipopt", nlp, opts)

    inf = math.inf
    lbw = np.array([-o.u_max] * NU + [-inf] * NX + [0.0] * NS)
    ubw = np.array([o.u_max] * NU + [inf] * NX + [inf] * NS)
    p = cfg.drive
    lbgi = np.array([0.0] * NX + [1.0 - p.band, -inf, -inf])
    ubgi = np.array([0.0] * NX + [inf, 1.0 + p.band, 1.0])
    return OcpNlp(cfg=cfg, steps=steps, solver=solver, lbx=np.tile(lbw, steps), ubx=np.tile(ubw, steps),
                  lbg=np.tile(lbgi, steps), ubg=np.tile(ubgi, steps), build_time=time.perf_counter() - t0)
