"""The QP of one real-time iteration: the per-unit closed-loop model, its linearisation along a guess, the
condensed QP (dense, :class:`Condensed`) or the multiple-shooting QP in its stage structure (:class:`Sparse`),
and the optional terminal cost (:func:`terminal_cost`). :mod:`ocp.control.rti` describes the method."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np

from ocp.control.grid_predictor import predicted_step
from ocp.model.backends import CASADI
from ocp.model.closed_loop import I_A, I_B, K_MRAW, step
from ocp.model.frames import rotate, rotation
from ocp.model.params import Config
from ocp.model.per_unit import state_scale
from ocp.model.pi_cascade import norm2

__all__ = ["NX", "NU", "FEAS_TOL", "SPARSE", "NO_CODEGEN", "LIBS", "next_state", "predicted", "Layout", "block_lengths",
           "terminal_cost", "frame", "Condensed", "Sparse"]

NX, NU, NS = 10, 2, 3
#: finite stand-in for an absent bound (some QP solvers stall on infinite ones)
_BIG = 1e3
#: largest constraint violation of an accepted QP solution (per unit)
FEAS_TOL = 1e-4
#: QP solvers of the uncondensed (sparse, stage-structured) QP; the others get the condensed one
SPARSE = ("hpipm",)
#: QP solvers whose CasADi interface cannot be code generated: they run on the Python path
NO_CODEGEN = ("qpoases", "proxqp", "piqp", "highs")
#: shared libraries of the CasADi wheel a generated QP call links against
LIBS = {"daqp": ("daqp",), "osqp": ("osqp",), "qrqp": (), "hpipm": ("hpipm", "blasfeo")}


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
def next_state(cfg: Config) -> ca.Function:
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


def predicted(cfg: Config, s: ca.MX, n: int) -> ca.MX:
    """(3, n) causal prediction on steps ``t .. t+n-1`` from the sequence estimate ``s`` of
    :mod:`ocp.control.grid_predictor` (its one formula, :func:`~ocp.control.grid_predictor.predicted_step`)."""
    return ca.horzcat(*[ca.vertcat(*predicted_step(s, k, cfg)) for k in range(n)])


def block_lengths(n: int, moves: int) -> tuple[int, ...]:
    """Steps of each control move over a prediction of ``n`` steps (move blocking).

    The first ``moves // 2`` moves last one step each (what is applied, and its near future, is resolved
    step by step); the others share the rest of the horizon in blocks as equal as can be (the longer ones
    last). ``moves >= n``: one move per step.
    """
    if moves >= n:
        return (1,) * n
    ones, rest = moves // 2, moves - moves // 2
    base, extra = divmod(n - ones, rest)
    return (1,) * ones + tuple(base + (1 if i >= rest - extra else 0) for i in range(rest))


@dataclass(frozen=True)
class Layout:
    """The condensed QP's sizes and the parts of ``mem``: the guess ``Z`` (10, N+1), ``U`` (2, N), the QP data.

    ``blocks``: steps of each control move (:func:`block_lengths`). The QP's variables are ``[du (2 nb),
    s (3 nb)]``: one move and the slacks ``s_v, s_i, s_m`` per block (:func:`_slacks`); its rows ``[v, i, m]``
    per step.
    """

    n: int
    blocks: tuple[int, ...]

    def __post_init__(self) -> None:
        if sum(self.blocks) != self.n:
            raise ValueError(f"blocks = {self.blocks} do not cover the horizon of {self.n} steps")

    @property
    def nb(self) -> int:
        return len(self.blocks)

    @property
    def width(self) -> int:
        """Columns of a step's sensitivities ``[Gam_k (2 nb) | Phi_k (10) | c_k (1)]``."""
        return NU * self.nb + NX + 1

    @property
    def nv(self) -> int:
        return (NU + NS) * self.nb

    @property
    def nc(self) -> int:
        return 3 * self.n

    @property
    def block_of(self) -> tuple[int, ...]:
        """(N,) the block of each step."""
        return tuple(b for b, ln in enumerate(self.blocks) for _ in range(ln))

    @property
    def first_step(self) -> tuple[int, ...]:
        """(nb,) the first step of each block."""
        return tuple(int(k) for k in np.cumsum((0,) + self.blocks[:-1]))

    def moves(self, cfg: Config) -> np.ndarray:
        """(2 N, 2 nb) ``E``: the per-step change of ``u`` (alpha-beta, step-major) is ``E du``. A block's
        move is held in the frame that rotates with the grid at its nominal frequency from the block's first
        step (held in alpha-beta, a move over a 7-step block is 30 degrees off the grid's rotation)."""
        E = np.zeros((NU * self.n, NU * self.nb))
        for k, b in enumerate(self.block_of):
            E[NU * k:NU * (k + 1), NU * b:NU * (b + 1)] = \
                rotation(cfg.drive.w_grid * cfg.drive.h * (k - self.first_step[b]))
        return E

    def parts(self) -> list[tuple[str, tuple[int, int]]]:
        n, nv, nc = self.n, self.nv, self.nc
        return [("Z", (NX, n + 1)), ("U", (NU, n)), ("H", (nv, nv)), ("g0", (nv, 1)), ("Gx", (nv, NX)),
                ("A", (nc, nv)), ("b0", (nc, 1)), ("Ax", (nc, NX)), ("S", (NX * n, self.width))]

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


def frame(cfg: Config, s: ca.MX, k: int) -> ca.MX:
    """``[cos, sin, tau_l]`` of the fundamental's positive sequence of the estimate ``s`` ``k`` steps later."""
    a, b = rotate(s[1], s[2], cfg.drive.w_grid * cfg.drive.h * k)
    norm = ca.fmax(ca.sqrt(a * a + b * b), 1.0)
    return ca.vertcat(a / norm, b / norm, s[0])


def _slacks(cfg: Config) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per slack ``[s_v, s_i, s_m]`` (of the v_dc band, the |i_g| limit and the |m_b + u| limit, per unit):
    the quadratic weight (the loss's ``alpha_v, alpha_i``; ``alpha_i`` for the modulation too), the L1 weight
    (the exact penalty ``rti.i_penalty`` on the current, 100 times it on the modulation, which the plant cannot
    exceed) and the lower bound. Every row of the QP is soft, so that no linearisation, however stale, makes
    it infeasible."""
    w, r = cfg.loss, cfg.rti
    return (np.array([2 * w.alpha_v, 2 * w.alpha_i, 2 * w.alpha_i]), np.array([0.0, r.i_penalty, 100 * r.i_penalty]),
            np.array([-_BIG, 0.0, 0.0]))


@lru_cache(maxsize=16)
def _condensing_step(cfg: Config, nb: int) -> ca.Function:
    """SX ``(S_k, A_k, B_k, R_k, e_k, a_k, Ji_k, Jm_k, Jmu_k, y_k) -> (S_{k+1}, rows_k)``: one step of condensing.

    ``S_k = [Gam_k | Phi_k | c_k]`` (10, 2 nb + 11) gives the state deviation ``dz_k = Gam_k du + Phi_k dz_0 +
    c_k``; ``B_k R_k`` acts on the move of the block ``e_k`` (one-hot (nb,)); ``a_k`` is the shooting defect;
    ``rows_k`` (3, 2 nb + 11) are ``[v_dc, |i_g|]`` at ``k+1`` and ``|m_b + u|`` at ``k``, linearised, in the
    same columns (``y_k = [v_dc, |i_g|, |m|]`` of the guess in the last). A matrix product that keeps the
    sparsity of the Jacobians: mapped over the horizon it is one loop in generated C, not ``N^2`` MX
    operations.
    """
    st = _stage(cfg)
    w = NU * nb + NX + 1
    S = ca.SX.sym("S", NX, w)
    A, B = ca.SX.sym("A", st.sparsity_out(1)), ca.SX.sym("B", st.sparsity_out(2))
    R, e, a = ca.SX.sym("R", NU, NU), ca.SX.sym("e", 1, nb), ca.SX.sym("a", NX)
    ji, jm, jmu = ca.SX.sym("ji", _current(cfg).sparsity_out(1)), ca.SX.sym("jm", st.sparsity_out(4)), \
        ca.SX.sym("jmu", st.sparsity_out(5))
    y = ca.SX.sym("y", 3)
    sc1 = state_scale(cfg)[1] / cfg.drive.v_ref
    m_row = ca.mtimes(jm, S) + ca.horzcat(ca.kron(e, ca.mtimes(jmu, R)), ca.SX(1, NX), y[2])
    S_next = ca.mtimes(A, S) + ca.horzcat(ca.kron(e, ca.mtimes(B, R)), ca.SX(NX, NX), a)
    last = ca.horzcat(ca.SX(1, w - 1), 1.0)
    rows = ca.vertcat(sc1 * S_next[1, :] + y[0] * last, ca.mtimes(ji, S_next) + y[1] * last, m_row)
    return ca.Function("rti_condensing_step", [S, A, B, R, e, a, ji, jm, jmu, y], [S_next, rows])


def _prepare(cfg: Config, lay: Layout, Z: ca.MX, U: ca.MX, D: ca.MX, frame: ca.MX) -> dict[str, ca.MX]:
    """Linearise along the guess ``Z`` (10, N+1), ``U`` (2, N) under ``D`` (3, N) and condense the QP;
    ``frame`` (3): the terminal cost's ``[cos, sin]`` of the positive sequence at step N and ``tau_l``."""
    n, nb, w, p, lw, r = lay.n, lay.nb, lay.width, cfg.drive, cfg.loss, cfg.rti
    sc1 = state_scale(cfg)[1] / p.v_ref  # v (per unit of v_ref) per unit of z[1]
    zn, A, B, m, Jmz, Jmu = _stage(cfg).map(n)(Z[:, :n], U, D)
    ip, Jiz = _current(cfg).map(n)(Z[:, 1:])
    E = lay.moves(cfg)
    R = ca.DM(np.hstack([E[NU * k:NU * (k + 1), NU * b:NU * (b + 1)] for k, b in enumerate(lay.block_of)]))
    onehot = ca.DM(np.eye(nb)[:, list(lay.block_of)].T.reshape(1, -1))
    S0 = ca.DM(np.hstack([np.zeros((NX, NU * nb)), np.eye(NX), np.zeros((NX, 1))]))
    y = ca.vertcat(Z[1, 1:] * sc1, ip, m)
    S, rows = _condensing_step(cfg, nb).mapaccum("rti_condense", n)(
        S0, A, B, R, onehot, zn - Z[:, 1:], Jiz, Jmz, Jmu, y)
    S_steps = ca.vertcat(*ca.horzsplit(S, w))  # (10 N, w): step k+1's sensitivities in rows 10 k ..
    rows = ca.vertcat(*ca.horzsplit(rows, w))  # (3 N, w)
    rows_u, rows_x, rows_b = rows[:, :NU * nb], rows[:, NU * nb:NU * nb + NX], rows[:, w - 1]
    # slack columns: per block [s_v, s_i, s_m]; rows per step [v + s_v, i - s_i, m - s_m]
    a_s = ca.DM.zeros(lay.nc, NS * nb)
    for k, b in enumerate(lay.block_of):
        a_s[3 * k, NS * b], a_s[3 * k + 1, NS * b + 1], a_s[3 * k + 2, NS * b + 2] = 1.0, -1.0, -1.0
    A_qp = ca.horzcat(rows_u, ca.sparsify(a_s))
    # Gauss-Newton Hessian and gradient (the QP minimises 1/2 x'Hx + g'x)
    sq, v_rows = np.sqrt(lw.alpha_nom), slice(0, lay.nc, 3)
    Ru, Rx, R0 = sq * rows_u[v_rows, :], sq * rows_x[v_rows, :], sq * (rows_b[v_rows] - 1.0)
    if r.terminal_weight > 0:  # z_N = Z_N + Gam_N du + Phi_N dz_0 + c_N
        lt, target = _terminal_rows(cfg, frame)
        S_n, st = S[:, w * (n - 1):], np.sqrt(r.terminal_weight)
        Ru = ca.vertcat(Ru, st * ca.mtimes(lt, S_n[:, :NU * nb]))
        Rx = ca.vertcat(Rx, st * ca.mtimes(lt, S_n[:, NU * nb:w - 1]))
        R0 = ca.vertcat(R0, st * (ca.mtimes(lt, Z[:, n] + S_n[:, w - 1]) - target))
    # |u|^2 and |du|^2 per step: E has orthonormal blocks, so E'E counts the steps of each move
    per_move = ca.DM(E.T @ E)
    per_block = np.repeat(lay.blocks, NS).astype(float)
    h_uu = 2 * (ca.mtimes(Ru.T, Ru) + (r.u_weight + r.levenberg) * per_move)
    quad, lin, _ = _slacks(cfg)
    h_ss = ca.diag(ca.DM(np.tile(quad, nb) * per_block))
    H = ca.diagcat(h_uu, ca.sparsify(h_ss))
    g0 = ca.vertcat(2 * (ca.mtimes(Ru.T, R0) + r.u_weight * ca.mtimes(ca.DM(E.T), ca.vec(U))),
                    ca.DM(np.tile(lin, nb) * per_block))
    Gx = ca.vertcat(2 * ca.mtimes(Ru.T, Rx), ca.MX(NS * nb, NX))
    return {"Z": Z, "U": U, "H": H, "g0": g0, "Gx": Gx, "A": A_qp, "b0": rows_b, "Ax": rows_x, "S": S_steps}


def _qp_solver(cfg: Config, lay: Layout) -> ca.Function:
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


def _bounds(cfg: Config, lay: Layout, U: ca.MX) -> tuple[ca.DM, ca.DM, ca.MX, ca.MX]:
    """Row bounds (lb, ub) before the constant part, and the box (lbx, ubx) of ``[du, s]`` (:func:`_du_box`)."""
    p, r, n, nb = cfg.drive, cfg.rti, lay.n, lay.nb
    lb = ca.DM(np.tile([1.0 - p.band, -_BIG, -_BIG], n))
    ub = ca.DM(np.tile([1.0 + p.band, r.i_limit, r.m_limit], n))
    boxes = [_du_box(cfg, U[:, k:k + ln]) for k, ln in zip(lay.first_step, lay.blocks)]
    lbx = ca.vertcat(*[lo for lo, _ in boxes], ca.DM(np.tile(_slacks(cfg)[2], nb)))
    ubx = ca.vertcat(*[hi for _, hi in boxes], ca.DM(np.full(NS * nb, _BIG)))
    return lb, ub, lbx, ubx


def _du_box(cfg: Config, U: ca.MX) -> tuple[ca.MX, ca.MX]:
    """Bounds (2,) of a move ``du`` held over the steps of the guess ``U`` (2, steps): ``|U_k + R_k du| <=
    u_max`` on each step and the trust region ``|du| <= trust_du``. Over one step the exact box; over more,
    through ``|R_k du|_inf <= sqrt(2) |du|_inf`` (``R_k`` the move's rotation, :meth:`Layout.moves`)."""
    r = cfg.rti
    if U.shape[1] == 1:
        return ca.fmax(-r.u_max - U, -r.trust_du), ca.fmin(r.u_max - U, r.trust_du)
    room = ca.fmax((r.u_max - ca.mmax(ca.fabs(U))) / np.sqrt(2.0), 0.0)
    return ca.repmat(ca.fmax(-room, -r.trust_du), NU, 1), ca.repmat(ca.fmin(room, r.trust_du), NU, 1)


class Condensed:
    """The condensed QP in ``[du, s]`` (dense solvers): ``mem`` = guess and the data of :func:`_prepare`."""

    def __init__(self, cfg: Config, lay: Layout):
        self.cfg, self.lay, self.size = cfg, lay, lay.size
        self.extra = ca.MX(0, 1)

    def prepare(self, Z: ca.MX, U: ca.MX, D: ca.MX, frame: ca.MX) -> ca.MX:
        return self.lay.join(_prepare(self.cfg, self.lay, Z, U, D, frame))

    def guess(self, mem: ca.MX) -> tuple[ca.MX, ca.MX]:
        """The linearisation point ``(Z (10, N+1), U (2, N))`` that ``mem`` was prepared at."""
        q = self.lay.split(mem)
        return q["Z"], q["U"]

    def feedback(self, mem: ca.MX, z0: ca.MX, w_du: Any) -> tuple[ca.MX, ca.MX, ca.MX, ca.MX, ca.MX]:
        """``(Z, U, du (2, N), dz (10, N+1), largest violation)`` of the QP at the measured ``z0``; ``w_du``: a
        weight of ``|du|^2`` per step added to the prepared QP's (a scalar)."""
        n, q = self.lay.n, self.lay.split(mem)
        E, ns = ca.DM(self.lay.moves(self.cfg)), NS * self.lay.nb
        H = q["H"] + ca.diagcat(2 * w_du * ca.mtimes(E.T, E), ca.DM(ns, ns))
        dz0 = z0 - q["Z"][:, 0]
        lb, ub, lbx, ubx = _bounds(self.cfg, self.lay, q["U"])
        shift = q["b0"] + ca.mtimes(q["Ax"], dz0)
        lba, uba = lb - shift, ub - shift
        sol = _qp_solver(self.cfg, self.lay)(h=H, g=q["g0"] + ca.mtimes(q["Gx"], dz0), a=q["A"], lba=lba,
                                             uba=uba, lbx=lbx, ubx=ubx)
        x = sol["x"]
        ax = ca.mtimes(q["A"], x)
        viol = ca.mmax(ca.vertcat(ax - uba, lba - ax, x - ubx, lbx - x))
        du = x[:NU * self.lay.nb]
        dz = ca.mtimes(q["S"], ca.vertcat(du, dz0, 1.0))
        u_steps = ca.mtimes(ca.DM(self.lay.moves(self.cfg)), du)
        return q["Z"], q["U"], ca.reshape(u_steps, NU, n), ca.horzcat(dz0, ca.reshape(dz, NX, n)), viol


class Sparse:
    """The uncondensed QP of multiple shooting, in the stage order HPIPM reads.

    Variables ``[x_0, w_0, x_1, w_1, ..., x_N]`` with ``x_k = dz_k`` (10) and ``w_k = [du_k (2), s_v,
    s_i, s_m]`` (the slacks of :func:`_slacks`; those of v_dc and |i_g| are the state ``k+1``'s, so that the
    last stage has no input); per stage ``k < N``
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
        quad, lin, _ = _slacks(cfg)
        # structurally diagonal even where a weight is 0: the feedback adds its |du|^2 weight there
        h_w = ca.DM(ca.Sparsity.diag(self.NW), [2 * (r.u_weight + r.levenberg)] * NU + list(quad))
        blocks, grads, rows, lbs, ubs = [], [], [], [], []
        for k in range(n):
            blocks += [q_x if k else ca.DM(NX, NX), h_w]
            v_bar = Z[1, k] * sc1
            grads += [2 * w.alpha_nom * (v_bar - 1.0) * e1.T if k else ca.DM.zeros(NX),
                      ca.vertcat(2 * r.u_weight * U[:, k], lin)]
            Ak, Bk = A[:, NX * k:NX * (k + 1)], B[:, NU * k:NU * (k + 1)]
            jiz, jmz = Jiz[:, NX * k:NX * (k + 1)], Jmz[:, NX * k:NX * (k + 1)]
            x_blk = ca.vertcat(Ak, sc1 * Ak[1, :], ca.mtimes(jiz, Ak), jmz)
            w_blk = ca.vertcat(ca.horzcat(Bk, ca.MX(NX, NS)), ca.horzcat(sc1 * Bk[1, :], 1.0, ca.MX(1, 2)),
                               ca.horzcat(ca.mtimes(jiz, Bk), ca.MX(1, 1), -1.0, ca.MX(1, 1)),
                               ca.horzcat(Jmu[:, NU * k:NU * (k + 1)], ca.MX(1, 2), -1.0))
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

    def guess(self, mem: ca.MX) -> tuple[ca.MX, ca.MX]:
        """The linearisation point ``(Z (10, N+1), U (2, N))`` that ``mem`` was prepared at."""
        q = self._split(mem)
        return ca.reshape(q["Z"], NX, self.n + 1), ca.reshape(q["U"], NU, self.n)

    def feedback(self, mem: ca.MX, z0: ca.MX, w_du: Any) -> tuple[ca.MX, ca.MX, ca.MX, ca.MX, ca.MX]:
        """As :meth:`Condensed.feedback`."""
        n, q = self.n, self._split(mem)
        Z, U = self.guess(mem)
        nw_k = NX + self.NW
        at_du = [nw_k * k + NX + j for k in range(n) for j in range(NU)]
        H_du = ca.MX(ca.Sparsity.triplet(self.nw, self.nw, at_du, at_du), ca.repmat(2 * w_du, len(at_du), 1))
        dz0 = z0 - Z[:, 0]
        big, s_lo = ca.DM.ones(NX) * _BIG, ca.DM(_slacks(self.cfg)[2])
        lbx, ubx = [dz0], [dz0]
        for k in range(n):
            du_lo, du_hi = _du_box(self.cfg, U[:, k])
            lbx += [ca.vertcat(du_lo, s_lo), -big]
            ubx += [ca.vertcat(du_hi, ca.DM.ones(NS) * _BIG), big]
        lbx, ubx = ca.vertcat(*lbx), ca.vertcat(*ubx)
        H, A = ca.MX(self.sp_h, q["H"]) + H_du, ca.MX(self.sp_a, q["A"])
        opts = {"N": n, "nx": [NX] * (n + 1), "nu": [self.NW] * n + [0], "ng": [3] * n + [0], "error_on_fail": False,
                "inf": _BIG, "hpipm": {"iter_max": 50, **{f"res_{k}_max": 1e-10 for k in "gbdm"}}}
        sol = ca.conic("rti_qp", "hpipm", {"h": self.sp_h, "a": self.sp_a}, opts)(
            h=H, g=q["g"], a=A, lba=q["lba"], uba=q["uba"], lbx=lbx, ubx=ubx)
        x = sol["x"]
        ax = ca.mtimes(A, x)
        viol = ca.mmax(ca.vertcat(ax - q["uba"], q["lba"] - ax, x - ubx, lbx - x))
        # the largest multiplier is an output of the step: HPIPM in an MX Function crashes when its
        # multipliers are not used
        self.extra = ca.mmax(ca.fabs(ca.vertcat(sol["lam_a"], sol["lam_x"])))
        xs = [x[nw_k * k:nw_k * k + NX] for k in range(n + 1)]
        du = [x[nw_k * k + NX:nw_k * k + NX + NU] for k in range(n)]
        return Z, U, ca.horzcat(*du), ca.horzcat(*xs), viol
