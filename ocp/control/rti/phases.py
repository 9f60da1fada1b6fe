"""The RTI's feedback and preparation phases as CasADi MX Functions of one graph, and their generated C."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np

from ocp.control.grid_predictor import n_sequences
from ocp.model.closed_loop import I_A, I_B
from ocp.model.params import Config
from ocp.model.per_unit import state_scale
from ocp.model.pi_cascade import norm2
from ocp.model.backends import CASADI
from ocp.runtime import codegen

from .qp import (FEAS_TOL, LIBS, NO_CODEGEN, NU, NX, SPARSE, Condensed, Layout, Sparse, block_lengths, frame,
                 next_state, predicted)

__all__ = ["RtiFunctions", "rti_functions"]


@dataclass(frozen=True)
class RtiFunctions:
    """The functions of one RTI configuration, and their compiled C.

    Attributes
    ----------
    feedback : ``rti_feedback(eta[10], d_in, mem) -> (u[2], sol, ok[3])``: the feedback phase; ``sol`` is what
        the preparation needs of it (the new guess, whether it is accepted, whether the fallback holds), ``ok =
        [QP accepted, its largest constraint violation, its largest multiplier]``; ``d_in`` is the measured
        sequence estimate ``[tau_l, v_+1 (2), v_-1 (2), ...]`` of :mod:`ocp.control.grid_predictor`
        (:func:`~ocp.control.grid_predictor.n_sequences`) (causal) or
        ``[d_t; ...; d_{t+N}]`` (3 (N+1), step-major) then that estimate (oracle), then a flag: 1 where the
        estimate changed kind (an event), and the feedback re-prepares its QP with it
    prepare : ``rti_prepare(eta[10], d_in, sol) -> mem_next``: shift (or cold start), then the next QP's data
    step : ``rti_step(eta, d_in, mem) -> (u, mem_next, ok)``: the two in one, for the C timing program
    init : ``rti_init(eta[10], d_in) -> mem``: the cold start (base-controller rollout)
    oracle : whether ``d_in`` holds the true future
    compiled : ``{name: shared library}`` of ``feedback``, ``prepare`` and ``step`` (empty without a C compiler
        or with ``rti.codegen = false``)
    libs : the libraries they link against
    """

    cfg: Config
    horizon: int
    oracle: bool
    feedback: ca.Function
    prepare: ca.Function
    step: ca.Function
    init: ca.Function
    compiled: dict[str, Any]
    libs: tuple[str, ...]

    def d_in(self, future: np.ndarray | None, seq: np.ndarray, t: int, fresh: bool = False) -> np.ndarray:
        """The ``d_in`` of step ``t``: the sequence estimate ``seq``, for the oracle after the true
        ``future[t..t+N]`` (``future`` (T + N + 1, 3)), then ``fresh`` (the causal estimate changed kind)."""
        head = [future[t:t + self.horizon + 1].ravel()] if self.oracle else []
        return np.concatenate([*head, seq, [float(fresh and not self.oracle)]])


@lru_cache(maxsize=8)
def rti_functions(cfg: Config, oracle: bool, horizon: int | None = None) -> RtiFunctions:
    """Build (and, with ``rti.codegen`` and a C compiler, compile) the RTI phases of ``cfg``.

    Parameters
    ----------
    cfg : model, loss and ``cfg.rti`` settings
    oracle : the step takes the true future disturbance instead of the measurement
    horizon : overrides ``cfg.rti.horizon``
    """
    n = horizon if horizon is not None else cfg.rti.horizon
    lay = Layout(n, block_lengths(n, cfg.rti.moves))
    sc = ca.DM(state_scale(cfg))
    eta = ca.MX.sym("eta", NX)
    ns = n_sequences(cfg)
    d_in = ca.MX.sym("d_in", 3 * (n + 1) * oracle + ns + 1)
    seq = d_in[-ns - 1:-1]  # the sequence estimate: the causal prediction, and the terminal cost's frame
    fresh = d_in[-1] > 0.5  # the estimate changed kind (an event): re-prepare the QP before the feedback
    size = Sparse(cfg, n).size if cfg.rti.qp_solver in SPARSE else lay.size
    mem = ca.MX.sym("mem", size + 1)  # the prepared QP, then 1 while the fallback holds
    D = ca.reshape(d_in[:3 * (n + 1)], 3, n + 1) if oracle else predicted(cfg, seq, n + 1)
    nxt = next_state(cfg)
    z0 = eta / sc

    def rollout(z_start: ca.MX, U: Any) -> ca.MX:
        """The states from ``z_start`` under the moves ``U`` (2, m) and ``D[:, 0..m-1]``: (m + 1) states."""
        zs = [z_start]
        for k in range(U.shape[1]):
            zs.append(nxt(zs[-1], U[:, k], D[:, k]))
        return ca.horzcat(*zs)

    def cold(z_start: ca.MX) -> tuple[ca.MX, ca.MX]:
        """Base-controller rollout over D[:, 0..N]: (N + 2) states."""
        return rollout(z_start, ca.DM.zeros(NU, n + 1)), ca.MX(NU, n)

    # feedback; after an event the QP prepared at the last step predicted the grid before it: prepare it again
    # around the plan's u rolled out from the measured state on the new prediction
    form = Sparse(cfg, n) if cfg.rti.qp_solver in SPARSE else Condensed(cfg, lay)
    qp_now = mem[:size]
    if cfg.rti.refresh:
        _, u_lin = form.guess(qp_now)
        qp_now = ca.if_else(fresh, form.prepare(rollout(z0, u_lin), u_lin, D[:, :n], frame(cfg, seq, n)), qp_now, True)
    v_pos, v_neg = norm2(CASADI, seq[1], seq[2]) / cfg.drive.V_g, norm2(CASADI, seq[3], seq[4]) / cfg.drive.V_g
    healthy = ca.logic_and(ca.fabs(v_pos - 1.0) < cfg.rpb.window_band, v_neg < cfg.rpb.window_neg)
    Zb, Ub, du, dz, viol = form.feedback(qp_now, z0, ca.if_else(healthy, cfg.rti.levenberg_healthy - cfg.rti.levenberg,
                                                                 0.0))
    i_meas = norm2(CASADI, eta[I_A], eta[I_B]) / cfg.drive.i_max
    # hysteresis: the fallback starts above trust_i and holds until the current is back below trust_release
    trusted = i_meas <= ca.if_else(mem[size] > 0.5, cfg.rti.trust_release, cfg.rti.trust_i)
    ok = ca.logic_and(viol <= FEAS_TOL, trusted)  # false for NaN too
    u_new = Ub + du
    u_out = ca.if_else(ok, u_new[:, 0], ca.DM.zeros(NU))
    z_new = Zb + dz
    sol = ca.vertcat(ca.vec(z_new), ca.vec(u_new), ok, trusted)
    checks = ca.vertcat(ok, viol, form.extra)
    fb_fn = ca.Function("rti_feedback", [eta, d_in, mem], [u_out, sol, checks], ["eta", "d_in", "mem"],
                        ["u", "sol", "ok"])

    # preparation: shift (warm start) or cold start, then the data of the next step's QP
    s_in = ca.MX.sym("sol", sol.shape[0])
    n_z = NX * (n + 1)
    zs, us = ca.reshape(s_in[:n_z], NX, n + 1), ca.reshape(s_in[n_z:n_z + NU * n], NU, n)
    ok_in, trusted_in = s_in[-2], s_in[-1]
    z_tail = nxt(zs[:, n], us[:, n - 1], D[:, n])
    z_warm = ca.horzcat(zs[:, 1:], z_tail)
    u_warm = ca.horzcat(us[:, 1:], us[:, n - 1])
    z_cold, u_cold = cold(z0)
    # short-circuit (the rollout only on a fallback)
    z_next = ca.if_else(ok_in, z_warm, z_cold[:, 1:], True)
    u_next = ca.if_else(ok_in, u_warm, u_cold)
    mem_next = ca.vertcat(form.prepare(z_next, u_next, D[:, 1:], frame(cfg, seq, n + 1)), 1 - trusted_in)
    prep_fn = ca.Function("rti_prepare", [eta, d_in, s_in], [mem_next], ["eta", "d_in", "sol"], ["mem_next"])

    u_fb, sol_fb, checks_fb = fb_fn(eta, d_in, mem)
    step_fn = ca.Function("rti_step", [eta, d_in, mem], [u_fb, prep_fn(eta, d_in, sol_fb), checks_fb],
                          ["eta", "d_in", "mem"], ["u", "mem_next", "ok"])
    z_init, u_init = cold(z0)
    init_fn = ca.Function("rti_init", [eta, d_in], [ca.vertcat(form.prepare(z_init[:, :n + 1], u_init, D[:, :n],
                                                                           frame(cfg, seq, n)), 0.0)],
                          ["eta", "d_in"], ["mem"])
    libs = LIBS.get(cfg.rti.qp_solver, ())
    compiled: dict[str, Any] = {}
    if cfg.rti.codegen and cfg.rti.qp_solver not in NO_CODEGEN:
        for f in (fb_fn, prep_fn, step_fn):
            so = codegen.compile_function(f, libs)
            if so is None:
                compiled = {}
                break
            compiled[f.name()] = so
    return RtiFunctions(cfg, n, oracle, fb_fn, prep_fn, step_fn, init_fn, compiled, libs)
