"""Real-time-iteration NMPC (``mpc-rti``): one Gauss-Newton SQP iteration per step, generated C.

The same prediction model and loss as the Ipopt NMPC of :mod:`ocp.control.mpc`, solved
the way real-time NMPC is done in practice (Diehl's real-time iteration, as in
acados): per sampling period one SQP iteration of the multiple-shooting
problem, split into

- a **feedback phase**: when ``eta_t`` is measured, one QP whose data were
  prepared beforehand is solved with the new initial-state deviation, and
  ``u_t`` is applied;
- a **preparation phase**: the primal solution is shifted by one step
  (warm start), the closed loop is linearised along it and the QP of the next
  step is condensed, before the next measurement arrives.

Model: the closed loop :func:`ocp.model.closed_loop.step` (plant + PI cascade, the
exact ``fmin``/``fmax`` clamps) over the rPB offset ``u``, in the per-unit
states of :func:`ocp.model.per_unit.state_scale`, multiple shooting over ``rti.horizon``
steps: ``z_{k+1} = F(z_k, u_k, d_k)``. Loss: the loss of ``docs/model.md`` (:mod:`ocp.model.loss`)
in slack form (``alpha_nom (v-1)^2 + alpha_v s_v^2 + alpha_i s_i^2`` with
``1 - band <= v + s_v <= 1 + band``, ``s_v`` free, and ``|i_g| / i_max - s_i
<= rti.i_limit`` (below), ``s_i >= 0``; at the optimum ``s_v^2`` is the squared band violation,
below or above, as :mod:`ocp.optimal.nlp`'s two slacks give it, with one QP variable
fewer per step), plus ``rti.u_weight |u_k|^2``. Its Gauss-Newton Hessian is exact in
the outputs (the loss is quadratic in ``v`` and the slacks).

Optional terminal cost (``rti.terminal_weight``, default 0; :func:`terminal_cost`): the v_dc
cost-to-go of the cascade alone from the last predicted state, from a discrete Lyapunov equation
on the linearised closed loop (measured on the hardest scenarios it made the iteration less robust
at every weight tried, ``docs/performance.md``).

Constraints, linearised along the guess: ``|m_b + u| <= rti.m_limit m_max`` (the
saturation stays inactive, as in the closed-loop NLP; the margin absorbs the error of the
linearised norm), ``|u_j| <= rti.u_max``,
and the current limit as a constraint ``|i_g| / i_max - s_i <= rti.i_limit``
whose slack costs the loss's ``alpha_i s_i^2`` plus an exact L1 penalty
``rti.i_penalty s_i``: the limit holds whenever the QP can keep it, with a
margin (``i_limit`` < 1) for the error of the linearised norm and of the
prediction.

Condensing: the state deviations are eliminated,
``dz_k = Phi_k dz_0 + Gamma_k du + c_k`` (``c_k`` carries the shooting
defects), leaving a dense QP in ``[du (2N), s (2N)]`` with ``3N`` rows, solved
by ``rti.qp_solver`` (default ``daqp``, a dual active-set solver for dense QPs;
the others of :data:`ocp.model.params.RTI_QP_SOLVERS` work too, those of
:data:`NO_CODEGEN` on the Python path only; on a 500-step phase loss, loaded
machine: daqp 114 us per step in C, osqp ~1 ms and 7 % failed QPs at its default
accuracy, qrqp ~20 ms, qpoases 0.4-0.6 ms on the Python path). ``rti.qp_solver =
"hpipm"`` instead solves the uncondensed multiple-shooting QP in its stage structure
(:class:`_Sparse`; Python path only: the generated code of the wheel's HPIPM interface
reports a failed solve on QPs that its Python interface solves in 6 iterations, and its
generated code then aborts the whole step; around HPIPM the cold start is not
short-circuited, which crashes it); from the same guess it gives the condensed QP's step to 1e-5 (its
interior-point tolerance). The initial-state
deviation enters the gradient and the row bounds linearly, so the feedback
phase is one QP solve and a matrix-vector product.

Fallback: a QP whose solution is not finite or violates its own constraints
(beyond 1e-4, per unit) counts as failed; the step applies ``u = 0`` (the base
controller) and the next guess is the base controller's rollout (cold start).
The same fallback applies while the measured ``|i_g|`` exceeds ``rti.trust_i i_max``: far
outside the region where the linearisation of the last step holds, the PI cascade's current
loop takes over until the current is back (a guard against the divergence of a single
Gauss-Newton iteration per step on deep, unbalanced faults); with ``rti.trust_release`` below
``trust_i`` the fallback holds until the current is below ``trust_release i_max`` (hysteresis, held
in the last entry of ``mem``). ``solver_success`` records each
step (False: fallback).

Prediction of the disturbance: **causal** (``mpc-rti``) is given the positive- and
negative-sequence estimate of :mod:`ocp.control.grid_predictor` (from the grid voltage measured up to
``t``; the load torque held) and rotates each sequence its own way over the horizon inside the
step; **oracle** (``mpc-rti-oracle``) is given the true ``d_{t..t+N}``.

The controller (:class:`Rti`, an :class:`ocp.control.protocol.SplitController`) is three CasADi MX
``Function`` s of one graph: ``rti_feedback(eta[10], d_in, mem) -> (u[2], sol, ok)`` (the QP with the new
initial state: what lies between the measurement and ``u``), ``rti_prepare(eta, d_in, sol) -> mem_next``
(shift, or cold start on a fallback, then the next QP's data) and, for timing the two in a C program,
the whole step ``rti_step(eta, d_in, mem) -> (u, mem_next, ok)``; ``mem`` holds the guess and the prepared
QP. The **C path** (default when a C compiler is present, ``rti.codegen``) compiles them with
:mod:`ocp.runtime.codegen` and calls them through ``ctypes``; the **Python path** evaluates the same
``Function`` s in CasADi's virtual machine, to the same ``u``. The driver (:mod:`ocp.control.driver`) times
the feedback phase (``step_time_feedback``: the latency) and the whole step, and on request the whole
step in a generated C program without Python (``step_time_c_program``): the figure a real-time engineer
reads, which the claims judge.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np

from ocp.model.backends import CASADI
from ocp.model.closed_loop import I_A, I_B, K_MRAW, step
from ocp.model.params import Config
from ocp.model.per_unit import state_scale
from ocp.model.pi_cascade import norm2
from ocp.model.scenarios import Profile, disturbance
from ocp.runtime import codegen

from .grid_predictor import NS as N_SEQ, SequenceEstimator, predicted_step
from .protocol import Program

__all__ = ["RtiFunctions", "rti_functions", "Rti", "make_mpc_rti", "make_mpc_rti_oracle"]

NX, NU, NS = 10, 2, 2
#: finite stand-in for an absent bound (some QP solvers stall on infinite ones)
_BIG = 1e3
#: largest constraint violation of an accepted QP solution (per unit)
_FEAS_TOL = 1e-4
#: QP solvers of the uncondensed (sparse, stage-structured) QP; the others get the condensed one
SPARSE = ("hpipm",)
#: QP solvers whose CasADi interface cannot be code generated: they run on the Python path
NO_CODEGEN = ("qpoases", "proxqp", "piqp", "highs", "hpipm")  # hpipm: its generated code fails here (below)
#: shared libraries of the CasADi wheel a generated QP call links against
_LIBS = {"daqp": ("daqp",), "osqp": ("osqp",), "qrqp": ()}


def _per_unit_step(cfg: Config) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX, ca.SX]:
    """Symbols ``z, u, d``, the per-unit next state ``z_next`` and ``m = |m_b + u| / m_max`` of one step."""
    sc = state_scale(cfg)
    z, u, d = ca.SX.sym("z", NX), ca.SX.sym("u", NU), ca.SX.sym("d", 3)
    eta = z * ca.DM(sc)
    nxt, sig = step([eta[i] for i in range(NX)], [u[0], u[1]], [d[0], d[1], d[2]], cfg, CASADI)
    return z, u, d, ca.vertcat(*nxt) / ca.DM(sc), sig[K_MRAW] / cfg.drive.m_max


@lru_cache(maxsize=8)
def _stage(cfg: Config) -> ca.Function:
    """SX ``stage(z, u, d) -> (z_next, A, B, m, Jm_z, Jm_u)`` in per-unit states; ``m = |m_b + u| / m_max``."""
    z, u, d, zn, m = _per_unit_step(cfg)
    return ca.Function("rti_stage", [z, u, d],
                       [zn, ca.jacobian(zn, z), ca.jacobian(zn, u), m, ca.jacobian(m, z), ca.jacobian(m, u)])


@lru_cache(maxsize=8)
def _next(cfg: Config) -> ca.Function:
    """SX ``next(z, u, d) -> z_next`` in per-unit states (the first output of :func:`_stage` alone)."""
    z, u, d, zn, _ = _per_unit_step(cfg)
    return ca.Function("rti_next", [z, u, d], [zn])


@lru_cache(maxsize=8)
def _current(cfg: Config) -> ca.Function:
    """SX ``current(z) -> (|i_g| / i_max, its gradient (1, 10))``."""
    sc = state_scale(cfg)
    z = ca.SX.sym("z", NX)
    i_pu = norm2(CASADI, z[I_A] * sc[I_A], z[I_B] * sc[I_B]) / cfg.drive.i_max
    return ca.Function("rti_current", [z], [i_pu, ca.jacobian(i_pu, z)])


def _predicted(cfg: Config, s: ca.MX, n: int) -> ca.MX:
    """(3, n) causal prediction on steps ``t .. t+n-1`` from the sequence estimate ``s`` (5) of
    :mod:`ocp.control.grid_predictor` (its one formula, :func:`~ocp.control.grid_predictor.predicted_step`)."""
    return ca.horzcat(*[ca.vertcat(*predicted_step(s, k, cfg)) for k in range(n)])


@dataclass(frozen=True)
class _Layout:
    """Offsets of the parts of ``mem``: the guess ``Z`` (10, N+1), ``U`` (2, N) and the QP data."""

    n: int

    @property
    def nv(self) -> int:
        return (NU + NS) * self.n

    @property
    def nc(self) -> int:
        return 3 * self.n

    def parts(self) -> list[tuple[str, tuple[int, int]]]:
        n, nv, nc = self.n, self.nv, self.nc
        return [("Z", (NX, n + 1)), ("U", (NU, n)), ("H", (nv, nv)), ("g0", (nv, 1)), ("Gx", (nv, NX)),
                ("A", (nc, nv)), ("b0", (nc, 1)), ("Ax", (nc, NX)), ("Phi", (NX * n, NX)),
                ("Gam", (NX * n, NU * n)), ("c", (NX * n, 1))]

    @property
    def size(self) -> int:
        return sum(r * c for _, (r, c) in self.parts())

    def split(self, mem: ca.MX) -> dict[str, ca.MX]:
        out, k = {}, 0
        for name, (r, c) in self.parts():
            out[name] = ca.reshape(mem[k:k + r * c], r, c)
            k += r * c
        return out

    def join(self, parts: dict[str, ca.MX]) -> ca.MX:
        return ca.vertcat(*[ca.vec(ca.densify(parts[name])) for name, _ in self.parts()])


@lru_cache(maxsize=8)
def terminal_cost(cfg: Config) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The terminal cost ``|L (T z_N - z_eq(tau_l))|^2`` in per-unit states: ``(L (10, 10), z_eq (10,), S (10,))``.

    The v_dc cost-to-go of the cascade alone (``u = 0``) from the last predicted state: with ``A`` the
    closed loop linearised at its steady state in the grid's dq frame (:func:`ocp.analysis.linearize.linearize_dq`,
    per unit) and ``Q = alpha_nom c' c`` the stage cost of v_dc, ``P = sum_k (A')^k Q A^k`` solves the
    discrete Lyapunov equation ``A' P A - P + Q = 0`` (``control.dlyap``), ``P = L' L``. ``T`` rotates the
    grid currents into the frame of the predicted positive sequence; the steady state at the load torque
    ``tau_l`` (N m) is ``z_eq + S (tau_l - tau_nominal)`` (the linearisation's own; within 2e-3 per unit of
    the true steady states between 0.3 and 1 tau_max). It prices the slow drift of the cascade's integrators,
    which the horizon does not see, at what it will cost once ``u`` returns to zero.
    """
    import control as ct

    from ocp.analysis.linearize import linearize_dq

    lin = linearize_dq(cfg)
    sc = state_scale(cfg)
    a_pu = lin.A * sc[None, :] / sc[:, None]
    c = np.zeros((1, NX))
    c[0, 1] = sc[1] / cfg.drive.v_ref
    P = np.asarray(ct.dlyap(a_pu.T, cfg.loss.alpha_nom * c.T @ c))
    lam, vec = np.linalg.eigh(0.5 * (P + P.T))
    L = np.sqrt(np.clip(lam, 0.0, None))[:, None] * vec.T
    S = np.linalg.solve(np.eye(NX) - lin.A, lin.column("tau_l")) / sc
    return L, lin.z / sc, S


def _terminal_rows(cfg: Config, frame: ca.MX) -> tuple[ca.MX, ca.MX]:
    """``(L T, L z_eq(tau_l))`` of the terminal residual ``L (T z_N - z_eq)``; ``frame = [cos, sin, tau_l]``."""
    L, z_eq, S = terminal_cost(cfg)
    c, s_ = frame[0], frame[1]
    T = ca.MX.eye(NX)
    T[2, 2], T[2, 3], T[3, 2], T[3, 3] = c, s_, -s_, c
    return ca.mtimes(ca.DM(L), T), ca.mtimes(ca.DM(L), ca.DM(z_eq) + ca.DM(S) * (frame[2] - cfg.drive.tau_l))


def _frame(cfg: Config, s: ca.MX, k: int) -> ca.MX:
    """``[cos, sin, tau_l]`` of the positive sequence of the estimate ``s`` (5) ``k`` steps later."""
    tau, a, b = predicted_step(ca.vertcat(s[:3], 0.0, 0.0), k, cfg)
    norm = ca.fmax(ca.sqrt(a * a + b * b), 1.0)
    return ca.vertcat(a / norm, b / norm, tau)


def _prepare(cfg: Config, lay: _Layout, Z: ca.MX, U: ca.MX, D: ca.MX, frame: ca.MX) -> dict[str, ca.MX]:
    """Linearise along the guess ``Z`` (10, N+1), ``U`` (2, N) under ``D`` (3, N) and condense the QP;
    ``frame`` (3): the terminal cost's ``[cos, sin]`` of the positive sequence at step N and ``tau_l``."""
    n, p, w, r = lay.n, cfg.drive, cfg.loss, cfg.rti
    sc1 = state_scale(cfg)[1] / p.v_ref  # v (per unit of v_ref) per unit of z[1]
    zn, A, B, m, Jmz, Jmu = _stage(cfg).map(n)(Z[:, :n], U, D)
    ip, Jiz = _current(cfg).map(n)(Z[:, 1:])
    a = zn - Z[:, 1:]  # shooting defects
    phi, gam, c = ca.MX.eye(NX), ca.MX(NX, NU * n), ca.MX(NX, 1)
    rows_u, rows_x, rows_b, phis, gams, cs = [], [], [], [], [], []
    rv_u, rv_x, rv_b = [], [], []
    for k in range(n):
        # |m_b + u| at stage k, in (dz_k, du_k)
        jmz = Jmz[:, NX * k:NX * (k + 1)]
        e_u = ca.horzcat(ca.MX(1, NU * k), Jmu[:, NU * k:NU * (k + 1)], ca.MX(1, NU * (n - k - 1)))
        m_row = (ca.mtimes(jmz, gam) + e_u, ca.mtimes(jmz, phi), m[k] + ca.mtimes(jmz, c))
        Ak, Bk = A[:, NX * k:NX * (k + 1)], B[:, NU * k:NU * (k + 1)]
        head = [ca.mtimes(Ak, gam[:, :NU * k])] if k else []
        gam = ca.horzcat(*head, Bk, ca.MX(NX, NU * (n - k - 1)))
        phi = ca.mtimes(Ak, phi)
        c = ca.mtimes(Ak, c) + a[:, k]
        phis.append(phi), gams.append(gam), cs.append(c)
        # v_dc and |i_g| at state k+1
        jiz = Jiz[:, NX * k:NX * (k + 1)]
        v_bar = Z[1, k + 1] * sc1
        rv_u.append(sc1 * gam[1, :]), rv_x.append(sc1 * phi[1, :]), rv_b.append(v_bar + sc1 * c[1])
        i_row = (ca.mtimes(jiz, gam), ca.mtimes(jiz, phi), ip[k] + ca.mtimes(jiz, c))
        rows_u += [sc1 * gam[1, :], i_row[0], m_row[0]]
        rows_x += [sc1 * phi[1, :], i_row[1], m_row[1]]
        rows_b += [v_bar + sc1 * c[1], i_row[2], m_row[2]]
    # slack columns: per stage [s_v, s_i]; rows per stage [v + s_v, i - s_i, m]
    a_s = ca.DM.zeros(lay.nc, NS * n)
    for k in range(n):
        a_s[3 * k, NS * k], a_s[3 * k + 1, NS * k + 1] = 1.0, -1.0
    A_qp = ca.horzcat(ca.vertcat(*rows_u), ca.sparsify(a_s))
    # Gauss-Newton Hessian and gradient (the QP minimises 1/2 x'Hx + g'x)
    sq = np.sqrt(w.alpha_nom)
    Ru, Rx, R0 = sq * ca.vertcat(*rv_u), sq * ca.vertcat(*rv_x), sq * (ca.vertcat(*rv_b) - 1.0)
    if r.terminal_weight > 0:  # z_N = Z_N + Phi_N dz_0 + Gam_N du + c_N
        lt, target = _terminal_rows(cfg, frame)
        st = np.sqrt(r.terminal_weight)
        Ru = ca.vertcat(Ru, st * ca.mtimes(lt, gam))
        Rx = ca.vertcat(Rx, st * ca.mtimes(lt, phi))
        R0 = ca.vertcat(R0, st * (ca.mtimes(lt, Z[:, n] + c) - target))
    u_vec = ca.vec(U)
    h_uu = 2 * (ca.mtimes(Ru.T, Ru) + (r.u_weight + r.levenberg) * ca.MX.eye(NU * n))
    h_ss = ca.diag(ca.DM(np.tile([2 * w.alpha_v, 2 * w.alpha_i], n)))
    H = ca.diagcat(h_uu, ca.sparsify(h_ss))
    g0 = ca.vertcat(2 * (ca.mtimes(Ru.T, R0) + r.u_weight * u_vec), ca.DM(np.tile([0.0, r.i_penalty], n)))
    Gx = ca.vertcat(2 * ca.mtimes(Ru.T, Rx), ca.MX(NS * n, NX))
    return {"Z": Z, "U": U, "H": H, "g0": g0, "Gx": Gx, "A": A_qp, "b0": ca.vertcat(*rows_b),
            "Ax": ca.vertcat(*rows_x), "Phi": ca.vertcat(*phis), "Gam": ca.vertcat(*gams), "c": ca.vertcat(*cs)}


def _qp_solver(cfg: Config, lay: _Layout) -> ca.Function:
    r = cfg.rti
    h_sp = ca.Sparsity.dense(lay.nv, lay.nv)
    a_sp = ca.Sparsity.dense(lay.nc, lay.nv)
    quiet: dict[str, dict[str, Any]] = {
        "qpoases": {"printLevel": "none"}, "osqp": {"osqp": {"verbose": False}},
        "highs": {"highs": {"output_flag": False}}, "proxqp": {"proxqp": {"verbose": False}},
        "piqp": {"piqp": {"verbose": False}},
        "qrqp": {"print_iter": False, "print_header": False, "print_info": False}}
    opts: dict[str, Any] = {"error_on_fail": False, **quiet.get(r.qp_solver, {})}
    return ca.conic("rti_qp", r.qp_solver, {"h": h_sp, "a": a_sp}, opts)


def _bounds(cfg: Config, lay: _Layout, U: ca.MX) -> tuple[ca.DM, ca.DM, ca.MX, ca.MX]:
    """Row bounds (lb, ub) before the constant part, and the box (lbx, ubx) of ``[du, s]``."""
    p, r, n = cfg.drive, cfg.rti, lay.n
    lb = ca.DM(np.tile([1.0 - p.band, -_BIG, -_BIG], n))
    ub = ca.DM(np.tile([1.0 + p.band, r.i_limit, r.m_limit], n))
    u_vec = ca.vec(U)
    lbx = ca.vertcat(-r.u_max - u_vec, ca.DM(np.tile([-_BIG, 0.0], n)))
    ubx = ca.vertcat(r.u_max - u_vec, ca.DM(np.tile([_BIG, _BIG], n)))
    return lb, ub, lbx, ubx


class _Condensed:
    """The condensed QP in ``[du, s]`` (dense solvers): ``mem`` = guess and the data of :func:`_prepare`."""

    def __init__(self, cfg: Config, lay: _Layout):
        self.cfg, self.lay, self.size = cfg, lay, lay.size
        self.extra = ca.MX(0, 1)

    def prepare(self, Z: ca.MX, U: ca.MX, D: ca.MX, frame: ca.MX) -> ca.MX:
        return self.lay.join(_prepare(self.cfg, self.lay, Z, U, D, frame))

    def feedback(self, mem: ca.MX, z0: ca.MX) -> tuple[ca.MX, ca.MX, ca.MX, ca.MX, ca.MX]:
        """``(Z, U, du (2, N), dz (10, N+1), largest violation)`` of the QP at the measured ``z0``."""
        n, q = self.lay.n, self.lay.split(mem)
        dz0 = z0 - q["Z"][:, 0]
        lb, ub, lbx, ubx = _bounds(self.cfg, self.lay, q["U"])
        shift = q["b0"] + ca.mtimes(q["Ax"], dz0)
        lba, uba = lb - shift, ub - shift
        sol = _qp_solver(self.cfg, self.lay)(h=q["H"], g=q["g0"] + ca.mtimes(q["Gx"], dz0), a=q["A"], lba=lba,
                                             uba=uba, lbx=lbx, ubx=ubx)
        x = sol["x"]
        ax = ca.mtimes(q["A"], x)
        viol = ca.mmax(ca.vertcat(ax - uba, lba - ax, x - ubx, lbx - x))
        dz = ca.mtimes(q["Phi"], dz0) + ca.mtimes(q["Gam"], x[:NU * n]) + q["c"]
        return q["Z"], q["U"], ca.reshape(x[:NU * n], NU, n), ca.horzcat(dz0, ca.reshape(dz, NX, n)), viol


class _Sparse:
    """The uncondensed QP of multiple shooting, in the stage order HPIPM reads.

    Variables ``[x_0, w_0, x_1, w_1, ..., x_N]`` with ``x_k = dz_k`` (10) and ``w_k = [du_k (2), s_v,
    s_i]`` (the slacks of the state ``k+1``, so that the last stage has no input); per stage ``k < N``
    the 10 dynamics rows ``A_k x_k + B_k du_k - x_{k+1} = -a_k`` and the 3 rows of the condensed QP
    written in ``(x_k, w_k)``: v_dc and |i_g| at ``k+1`` through the linearised step, ``|m_b + u|``
    at ``k``. ``x_0`` is fixed to the measured deviation by its bounds. ``mem`` holds the guess and
    the nonzeros of the QP's matrices (their sparsity is fixed). No condensing: the preparation is
    the stage linearisation alone; the QP solver exploits the stage structure.
    """

    NW = NU + NS

    def __init__(self, cfg: Config, n: int):
        self.cfg, self.n = cfg, n
        self.extra = ca.MX(0, 1)
        Z, U, D = ca.MX.sym("Z", NX, n + 1), ca.MX.sym("U", NU, n), ca.MX.sym("D", 3, n)
        H, g, A, lba, uba = self._qp(Z, U, D)
        self.sp_h, self.sp_a = H.sparsity(), A.sparsity()
        self.parts = [("Z", NX * (n + 1)), ("U", NU * n), ("H", H.nnz()), ("g", g.numel()), ("A", A.nnz()),
                      ("lba", lba.numel()), ("uba", uba.numel())]
        self.size = sum(k for _, k in self.parts)

    @property
    def nw(self) -> int:
        return NX * (self.n + 1) + self.NW * self.n

    def _qp(self, Z: ca.MX, U: ca.MX, D: ca.MX) -> tuple[ca.MX, ...]:
        cfg, n, nw_k = self.cfg, self.n, NX + self.NW
        p, w, r = cfg.drive, cfg.loss, cfg.rti
        sc1 = state_scale(cfg)[1] / p.v_ref
        zn, A, B, m, Jmz, Jmu = _stage(cfg).map(n)(Z[:, :n], U, D)
        ip, Jiz = _current(cfg).map(n)(Z[:, 1:])
        a = zn - Z[:, 1:]
        e1 = ca.DM.zeros(1, NX)
        e1[1] = sc1
        q_x = 2 * w.alpha_nom * ca.mtimes(e1.T, e1)
        h_w = ca.diag(ca.DM([2 * (r.u_weight + r.levenberg)] * NU + [2 * w.alpha_v, 2 * w.alpha_i]))
        blocks, grads, rows, lbs, ubs = [], [], [], [], []
        for k in range(n):
            blocks += [q_x if k else ca.DM(NX, NX), h_w]
            v_bar = Z[1, k] * sc1
            grads += [2 * w.alpha_nom * (v_bar - 1.0) * e1.T if k else ca.DM.zeros(NX),
                      ca.vertcat(2 * r.u_weight * U[:, k], 0.0, r.i_penalty)]
            Ak, Bk = A[:, NX * k:NX * (k + 1)], B[:, NU * k:NU * (k + 1)]
            jiz, jmz = Jiz[:, NX * k:NX * (k + 1)], Jmz[:, NX * k:NX * (k + 1)]
            x_blk = ca.vertcat(Ak, sc1 * Ak[1, :], ca.mtimes(jiz, Ak), jmz)
            w_blk = ca.vertcat(ca.horzcat(Bk, ca.MX(NX, NS)), ca.horzcat(sc1 * Bk[1, :], 1.0, ca.MX(1, 1)),
                               ca.horzcat(ca.mtimes(jiz, Bk), ca.MX(1, 1), -1.0),
                               ca.horzcat(Jmu[:, NU * k:NU * (k + 1)], ca.MX(1, NS)))
            nxt_blk = ca.vertcat(-ca.DM.eye(NX), ca.DM(3, NX))
            rows.append(ca.horzcat(ca.MX(NX + 3, nw_k * k), x_blk, w_blk, nxt_blk,
                                   ca.MX(NX + 3, nw_k * (n - k - 1))))
            v_next, i_next = Z[1, k + 1] * sc1, ip[k]
            const = ca.vertcat(-a[:, k], -(v_next + sc1 * a[1, k]), -(i_next + ca.mtimes(jiz, a[:, k])), -m[k])
            lbs.append(const + ca.vertcat(ca.DM.zeros(NX), 1.0 - p.band, -_BIG, -_BIG))
            ubs.append(const + ca.vertcat(ca.DM.zeros(NX), 1.0 + p.band, r.i_limit, r.m_limit))
        blocks.append(q_x)
        v_bar = Z[1, n] * sc1
        grads.append(2 * w.alpha_nom * (v_bar - 1.0) * e1.T)
        H = ca.diagcat(*[ca.MX(b) for b in blocks])
        return H, ca.vertcat(*grads), ca.vertcat(*rows), ca.vertcat(*lbs), ca.vertcat(*ubs)

    def _split(self, mem: ca.MX) -> dict[str, ca.MX]:
        out, k = {}, 0
        for name, size in self.parts:
            out[name] = mem[k:k + size]
            k += size
        return out

    def prepare(self, Z: ca.MX, U: ca.MX, D: ca.MX, frame: ca.MX) -> ca.MX:
        """The QP data along the guess (``frame``, of the terminal cost, unused: no terminal cost here)."""
        H, g, A, lba, uba = self._qp(Z, U, D)
        return ca.vertcat(ca.vec(Z), ca.vec(U), H.nz[:], g, A.nz[:], lba, uba)

    def feedback(self, mem: ca.MX, z0: ca.MX) -> tuple[ca.MX, ca.MX, ca.MX, ca.MX, ca.MX]:
        n, r = self.n, self.cfg.rti
        q = self._split(mem)
        Z, U = ca.reshape(q["Z"], NX, n + 1), ca.reshape(q["U"], NU, n)
        dz0 = z0 - Z[:, 0]
        big = ca.DM.ones(NX) * _BIG
        lbx, ubx = [dz0], [dz0]
        for k in range(n):
            lbx += [ca.vertcat(-r.u_max - U[:, k], -_BIG, 0.0), -big]
            ubx += [ca.vertcat(r.u_max - U[:, k], _BIG, _BIG), big]
        lbx, ubx = ca.vertcat(*lbx), ca.vertcat(*ubx)
        H, A = ca.MX(self.sp_h, q["H"]), ca.MX(self.sp_a, q["A"])
        opts = {"N": n, "nx": [NX] * (n + 1), "nu": [self.NW] * n + [0], "ng": [3] * n + [0], "error_on_fail": False,
                "inf": _BIG, "hpipm": {"iter_max": 30}}
        sol = ca.conic("rti_qp", "hpipm", {"h": self.sp_h, "a": self.sp_a}, opts)(
            h=H, g=q["g"], a=A, lba=q["lba"], uba=q["uba"], lbx=lbx, ubx=ubx)
        x = sol["x"]
        ax = ca.mtimes(A, x)
        viol = ca.mmax(ca.vertcat(ax - q["uba"], q["lba"] - ax, x - ubx, lbx - x))
        # the largest multiplier is an output of the step: HPIPM in an MX Function crashes when its
        # multipliers are not used
        self.extra = ca.mmax(ca.fabs(ca.vertcat(sol["lam_a"], sol["lam_x"])))
        nw_k = NX + self.NW
        xs = [x[nw_k * k:nw_k * k + NX] for k in range(n + 1)]
        du = [x[nw_k * k + NX:nw_k * k + NX + NU] for k in range(n)]
        return Z, U, ca.horzcat(*du), ca.horzcat(*xs), viol


@dataclass(frozen=True)
class RtiFunctions:
    """The functions of one RTI configuration, and their compiled C.

    Attributes
    ----------
    feedback : ``rti_feedback(eta[10], d_in, mem) -> (u[2], sol, ok[3])``: the feedback phase; ``sol`` is what
        the preparation needs of it (the new guess, whether it is accepted, whether the fallback holds), ``ok =
        [QP accepted, its largest constraint violation, its largest multiplier]``; ``d_in`` is the measured
        sequence estimate ``[tau_l, v+ (2), v- (2)]`` of :mod:`ocp.control.grid_predictor` (5) (causal) or
        ``[d_t; ...; d_{t+N}]`` (3 (N+1), step-major) then that estimate (oracle)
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

    def d_in(self, future: np.ndarray | None, seq: np.ndarray, t: int) -> np.ndarray:
        """The ``d_in`` of step ``t``: the sequence estimate ``seq`` (5,), for the oracle after the true
        ``future[t..t+N]`` (``future`` (T + N + 1, 3))."""
        return np.concatenate([future[t:t + self.horizon + 1].ravel(), seq]) if self.oracle else seq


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
    lay = _Layout(n)
    sc = ca.DM(state_scale(cfg))
    eta = ca.MX.sym("eta", NX)
    d_in = ca.MX.sym("d_in", 3 * (n + 1) + N_SEQ if oracle else N_SEQ)
    seq = d_in[-N_SEQ:]  # the sequence estimate: the causal prediction, and the terminal cost's frame
    size = _Sparse(cfg, n).size if cfg.rti.qp_solver in SPARSE else lay.size
    mem = ca.MX.sym("mem", size + 1)  # the prepared QP, then 1 while the fallback holds
    D = ca.reshape(d_in[:3 * (n + 1)], 3, n + 1) if oracle else _predicted(cfg, seq, n + 1)
    nxt = _next(cfg)
    z0 = eta / sc

    def cold(z_start: ca.MX) -> tuple[ca.MX, ca.MX]:
        """Base-controller rollout over D[:, 0..N]: (N + 2) states."""
        zs = [z_start]
        for k in range(n + 1):
            zs.append(nxt(zs[-1], ca.DM.zeros(NU), D[:, k]))
        return ca.horzcat(*zs), ca.MX(NU, n)

    # feedback
    form = _Sparse(cfg, n) if cfg.rti.qp_solver in SPARSE else _Condensed(cfg, lay)
    Zb, Ub, du, dz, viol = form.feedback(mem[:size], z0)
    i_meas = norm2(CASADI, eta[I_A], eta[I_B]) / cfg.drive.i_max
    # hysteresis: the fallback starts above trust_i and holds until the current is back below trust_release
    trusted = i_meas <= ca.if_else(mem[size] > 0.5, cfg.rti.trust_release, cfg.rti.trust_i)
    ok = ca.logic_and(viol <= _FEAS_TOL, trusted)  # false for NaN too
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
    mem_next = ca.vertcat(form.prepare(z_next, u_next, D[:, 1:], _frame(cfg, seq, n + 1)), 1 - trusted_in)
    prep_fn = ca.Function("rti_prepare", [eta, d_in, s_in], [mem_next], ["eta", "d_in", "sol"], ["mem_next"])

    u_fb, sol_fb, checks_fb = fb_fn(eta, d_in, mem)
    step_fn = ca.Function("rti_step", [eta, d_in, mem], [u_fb, prep_fn(eta, d_in, sol_fb), checks_fb],
                          ["eta", "d_in", "mem"], ["u", "mem_next", "ok"])
    z_init, u_init = cold(z0)
    init_fn = ca.Function("rti_init", [eta, d_in], [ca.vertcat(form.prepare(z_init[:, :n + 1], u_init, D[:, :n],
                                                                           _frame(cfg, seq, n)), 0.0)],
                          ["eta", "d_in"], ["mem"])
    libs = _LIBS.get(cfg.rti.qp_solver, ())
    compiled: dict[str, Any] = {}
    if cfg.rti.codegen and cfg.rti.qp_solver not in NO_CODEGEN:
        for f in (fb_fn, prep_fn, step_fn):
            so = codegen.compile_function(f, libs)
            if so is None:
                compiled = {}
                break
            compiled[f.name()] = so
    return RtiFunctions(cfg, n, oracle, fb_fn, prep_fn, step_fn, init_fn, compiled, libs)


class _Phase:
    """One phase function on the C path (its buffers through ``ctypes``) or on CasADi's virtual machine."""

    def __init__(self, f: ca.Function, so: Any):
        self._cf = codegen.CFunction(f, so) if so is not None else None
        self._f = f

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        if self._cf is None:
            return [np.asarray(v).ravel() for v in self._f(*args)] if self._f.n_out() > 1 else \
                [np.asarray(self._f(*args)).ravel()]
        for buf, a in zip(self._cf.inputs, args):
            buf[:] = a
        self._cf()
        return [o.copy() for o in self._cf.outputs]


class Rti:
    """The RTI NMPC as a split controller (:class:`ocp.control.protocol.SplitController`).

    Parameters
    ----------
    cfg : the model it predicts with (``cfg.rti``)
    oracle : predict with the true future disturbance of the drive it acts on
    horizon : overrides ``cfg.rti.horizon``
    path : ``"c"`` (generated C through ctypes), ``"python"`` (the CasADi Functions) or ``"auto"`` (C when
        compiled, else Python)
    """

    cascade = None

    def __init__(self, cfg: Config, oracle: bool, horizon: int | None = None, path: str = "auto"):
        if path not in ("auto", "c", "python"):
            raise ValueError(f"path = {path!r} is invalid: must be 'auto', 'c' or 'python'")
        fns = rti_functions(cfg, oracle, horizon)
        if path == "c" and not fns.compiled:
            raise RuntimeError("the C path needs a C compiler (and rti.codegen = true)")
        self.cfg, self.fns = cfg, fns
        self.in_c = bool(fns.compiled) and path != "python"
        so = fns.compiled if self.in_c else {}
        self._feedback = _Phase(fns.feedback, so.get("rti_feedback"))
        self._prepare = _Phase(fns.prepare, so.get("rti_prepare"))

    def reset(self, eta0: np.ndarray, profile: Profile, plant: Config) -> None:
        """A cold start at the first measurement; the oracle reads the future of ``plant``'s disturbance (its
        grid may be off the model's V_g, f_grid), the causal controller starts its sequence estimator."""
        n = self.fns.horizon
        self._future = disturbance(dataclasses.replace(profile, steps=profile.steps + n + 1), plant.drive) \
            if self.fns.oracle else None
        self._estimator = SequenceEstimator(self.cfg)
        self._ok = np.zeros(profile.steps, dtype=bool)
        self._etas: list[np.ndarray] = []
        self._d_ins: list[np.ndarray] = []
        self._mem = self._mem0 = self._sol = None
        self._t = 0

    def feedback(self, eta: np.ndarray, d: np.ndarray) -> np.ndarray:
        """``u`` (2,) from the measurement and the QP prepared at the last step (0 on a fallback)."""
        t = self._t
        d_in = self.fns.d_in(self._future, self._estimator.update(d), t)
        if self._mem is None:
            self._mem = self._mem0 = np.asarray(self.fns.init(eta, d_in)).ravel()
        self._eta, self._d_in = np.array(eta, dtype=float), d_in
        self._etas.append(self._eta)
        self._d_ins.append(d_in)
        try:
            u, self._sol, checks = self._feedback(eta, d_in, self._mem)
        except RuntimeError:  # a QP plugin refused its data (e.g. NaN; Python path): fallback and cold start
            self._sol = None
            return np.zeros(NU)
        self._ok[t] = checks[0] > 0.5
        return u

    def prepare(self) -> None:
        """The next step's QP (after a refused QP: a cold start at the last measurement)."""
        if self._sol is None:
            self._mem = np.asarray(self.fns.init(self._eta, self._d_in)).ravel()
        else:
            self._mem = self._prepare(self._eta, self._d_in, self._sol)[0]
        self._t += 1

    def step(self, eta: np.ndarray, d: np.ndarray) -> np.ndarray:
        """:meth:`feedback` then :meth:`prepare`."""
        u = self.feedback(eta, d)
        self.prepare()
        return u

    def record(self) -> dict[str, np.ndarray]:
        """``solver_success`` (T,) bool (False: the QP failed or the fallback held, ``u = 0`` applied) and
        ``c_path`` (bool, 0-d)."""
        return {"solver_success": self._ok, "c_path": np.array(self.in_c)}

    def program(self) -> Program | None:
        """The run's whole steps (``rti_step``, its memory carried) for timing in a C program; None off the C
        path."""
        if not self.in_c or not self._etas:
            return None
        return Program(function=self.fns.step, first=[self._etas[0], self._d_ins[0], self._mem0],
                       inputs=[[e, d] for e, d in zip(self._etas[1:], self._d_ins[1:])], carry=[(1, 2)],
                       libs=self.fns.libs)


def make_mpc_rti(cfg: Config, *, path: str = "auto", **_: Any) -> Rti:
    """Causal RTI NMPC (grid voltage predicted from its estimated sequences)."""
    return Rti(cfg, oracle=False, path=path)


def make_mpc_rti_oracle(cfg: Config, *, path: str = "auto", **_: Any) -> Rti:
    """Oracle RTI NMPC (knows the future grid voltage)."""
    return Rti(cfg, oracle=True, path=path)
