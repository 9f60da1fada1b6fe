"""The closed loop (plant + PI cascade) on each backend, and fast CasADi simulation.

State order (``docs/model.md``): ``eta = [w, v_dc, i_a, i_b, xi_w, i_dc, xi_d, xi_q, e_f, i_f]``;
disturbance ``d = [tau_l, v_g_alpha, v_g_beta]``; rPB offset ``u = [u_a, u_b]``.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any, Sequence

import casadi as ca
import numpy as np

from .backends import CASADI, Ops
from .params import ENVELOPE, Config
from .pi_cascade import norm2, pi_cascade
from .plant import plant_step

__all__ = ["STATES", "SIGNALS", "I_A", "I_B", "K_TAU", "K_M", "K_MB", "K_MRAW", "i_g_norm", "m_g_norm",
           "DivergedError", "check_envelope", "step", "closed_loop_function", "signals_function", "simulate",
           "torch_step", "torch_rows", "torch_signals"]

STATES = ("w", "v_dc", "i_a", "i_b", "xi_w", "i_dc", "xi_d", "xi_q", "e_f", "i_f")
SIGNALS = ("tau_m", "m_a", "m_b", "mb_a", "mb_b", "m_norm_raw", "i_ref_a", "i_ref_b", "p_ref",
           "v_norm", "i_norm", "p_max")
#: indices of the grid current ``i_g`` (alpha, beta) in ``eta``
I_A, I_B = STATES.index("i_a"), STATES.index("i_b")
#: indices in the signals of the motor torque, of ``m_g`` and ``m_b`` (their alpha component; beta follows)
#: and of ``|m_b + u|`` before the saturation
K_TAU, K_M, K_MB, K_MRAW = (SIGNALS.index(k) for k in ("tau_m", "m_a", "mb_a", "m_norm_raw"))


def i_g_norm(eta: np.ndarray) -> np.ndarray:
    """``|i_g|`` of states ``eta`` (..., 10), or of differences of states: shape (...), A."""
    return np.hypot(eta[..., I_A], eta[..., I_B])


def m_g_norm(signals: np.ndarray) -> np.ndarray:
    """``|m_g|`` after the saturation, from signals (..., len(SIGNALS)): shape (...), per unit of v_dc."""
    return np.hypot(signals[..., K_M], signals[..., K_M + 1])


def step(eta: list[Any], u: list[Any], d: list[Any], cfg: Config, ops: Ops) -> tuple[list[Any], list[Any]]:
    """One closed-loop step: ``eta_{t+1}`` and the signals of :data:`SIGNALS` at t."""
    p, c = cfg.drive, cfg.controller
    out = pi_cascade(eta, u, d, p, c, ops)
    w, v_dc, i_a, i_b = plant_step(eta[0], eta[1], eta[2], eta[3], out.tau_m, out.m_a, out.m_b,
                                   d[0], d[1], d[2], p)
    eta_next = [w, v_dc, i_a, i_b, out.xi_w, out.i_dc, out.xi_d, out.xi_q, out.e_f, out.i_f]
    signals = [out.tau_m, out.m_a, out.m_b, out.mb_a, out.mb_b, out.m_norm_raw, out.i_ref_a,
               out.i_ref_b, out.p_ref, out.v_norm, norm2(ops, eta[I_A], eta[I_B]), out.p_max]
    return eta_next, signals


def _symbolic(cfg: Config) -> tuple[ca.SX, ca.SX, ca.SX, list[Any], list[Any]]:
    eta = ca.SX.sym("eta", 10)
    u = ca.SX.sym("u", 2)
    d = ca.SX.sym("d", 3)
    nxt, sig = step([eta[i] for i in range(10)], [u[0], u[1]], [d[0], d[1], d[2]], cfg, CASADI)
    return eta, u, d, nxt, sig


@lru_cache(maxsize=16)
def closed_loop_function(cfg: Config) -> ca.Function:
    """CasADi SX ``closed_loop(eta[10], u[2], d[3]) -> eta_next[10]``."""
    eta, u, d, nxt, _ = _symbolic(cfg)
    return ca.Function("closed_loop", [eta, u, d], [ca.vertcat(*nxt)], ["eta", "u", "d"], ["eta_next"])


@lru_cache(maxsize=16)
def signals_function(cfg: Config) -> ca.Function:
    """CasADi SX ``signals(eta, u, d) -> s[len(SIGNALS)]`` at step t."""
    eta, u, d, _, sig = _symbolic(cfg)
    return ca.Function("signals", [eta, u, d], [ca.vertcat(*sig)], ["eta", "u", "d"], ["s"])


@lru_cache(maxsize=32)
def _rollout(cfg: Config, n: int) -> ca.Function:
    return closed_loop_function(cfg).mapaccum("rollout", n)


@lru_cache(maxsize=32)
def _signals_map(cfg: Config, n: int) -> ca.Function:
    return signals_function(cfg).map(n)


class DivergedError(ValueError):
    """A run diverged: a simulated state became non-finite or left the physical envelope
    (:data:`ocp.model.params.ENVELOPE`), or a training loss became NaN or infinite (:mod:`rpb.train`)."""


def check_envelope(cfg: Config, eta: np.ndarray, d: np.ndarray | None = None, u: np.ndarray | None = None) -> None:
    """Raise :class:`DivergedError` naming the first step, the state and the likely cause where
    ``eta`` (T+1, 10) is non-finite or outside :data:`ocp.model.params.ENVELOPE`; ``d`` (T, 3) and ``u``
    (T, 2), when given, name a non-finite input as the cause. It only looks (vectorised, a few
    operations per step).
    """
    p, e = cfg.drive, ENVELOPE
    eta = np.asarray(eta)
    v_dc, w = eta[:, 1], eta[:, 0]
    with np.errstate(over="ignore", invalid="ignore"):
        i_g = i_g_norm(eta)
        bad = ~np.isfinite(eta).all(axis=1) | (v_dc < 0.0) | (v_dc > e.v_dc_max * p.v_ref) \
            | (i_g > e.i_g_max * p.i_max) | (np.abs(w) > e.w_max * p.w_ref)
    if not bad.any():
        return
    k = int(np.argmax(bad))
    x, v_max, i_max, w_max = eta[k], e.v_dc_max * p.v_ref, e.i_g_max * p.i_max, e.w_max * p.w_ref
    if not np.isfinite(x).all():
        j = int(np.argmax(~np.isfinite(x)))
        state = f"{STATES[j]} = {x[j]}"
    elif not 0.0 <= x[1] <= v_max:
        state = f"v_dc = {x[1]:.4g} V (allowed [0, {v_max:.4g}] V)"
    elif i_g[k] > i_max:
        state = f"|i_g| = {i_g[k]:.4g} A (allowed <= {i_max:.4g} A)"
    else:
        state = f"w = {x[0]:.4g} rad/s (allowed |w| <= {w_max:.4g} rad/s)"
    cause = "the closed loop is unstable with this configuration (check the [drive] and [controller] values, " \
            "e.g. with afe tune) or the controller drives it out"
    for name, arr, what in (("d", d, "the disturbance (load torque or grid voltage) of the profile"),
                            ("u", u, "the controller's offset u (a checkpoint with non-finite or huge weights?)")):
        if arr is not None:
            rows = np.flatnonzero(~np.isfinite(np.asarray(arr)[:k]).all(axis=1))
            if rows.size:
                cause = f"{what} is not finite from step {rows[0]}"
                break
    raise DivergedError(f"the run diverged at step {k} (t = {k * p.h:.4g} s): {state}, outside the physical "
                        f"envelope of ocp.model.params.ENVELOPE; likely cause: {cause}")


def simulate(cfg: Config, eta0: np.ndarray, d: np.ndarray, u: np.ndarray | None = None,
             with_signals: bool = True) -> dict[str, np.ndarray]:
    """Simulate the closed loop on the CasADi path (``mapaccum``).

    Parameters
    ----------
    eta0 : (10,) initial state
    d : (T, 3) disturbance ``[tau_l, v_a, v_b]`` per step
    u : (T, 2) rPB offset per step, zero when None

    Returns
    -------
    dict with ``eta`` (T+1, 10), ``d`` (T, 3), ``u`` (T, 2) and, when asked,
    ``signals`` (T, len(SIGNALS)) evaluated at steps 0..T-1.

    Raises :class:`DivergedError` (:func:`check_envelope`) when the state becomes non-finite or
    leaves the physical envelope.
    """
    d = np.asarray(d, dtype=float)
    if d.ndim != 2 or d.shape[1] != 3:
        raise ValueError(f"d must have shape (T, 3), got {d.shape}")
    n = d.shape[0]
    u = np.zeros((n, 2)) if u is None else np.asarray(u, dtype=float)
    if u.shape != (n, 2):
        raise ValueError(f"u must have shape ({n}, 2), got {u.shape}")
    eta0 = np.asarray(eta0, dtype=float).reshape(10)
    traj = np.asarray(_rollout(cfg, n)(eta0, u.T, d.T)).T
    eta = np.vstack([eta0, traj])
    check_envelope(cfg, eta, d, u)
    out = {"eta": eta, "d": d, "u": u}
    if with_signals:
        out["signals"] = np.asarray(_signals_map(cfg, n)(eta[:-1].T, u.T, d.T)).T
    return out


def _torch_ops() -> Ops:
    from .backends import TORCH

    if TORCH is None:
        raise ImportError("torch is not installed")
    return TORCH


def _torch_eval(eta: Any, u: Any, d: Any, cfg: Config) -> tuple[list[Any], list[Any]]:
    return step(list(eta.unbind(-1)), list(u.unbind(-1)), list(d.unbind(-1)), cfg, _torch_ops())


def torch_rows(eta: Sequence[Any], u: Sequence[Any], d: Sequence[Any], cfg: Config) -> list[Any]:
    """Feature-major batched torch closed loop: the rows of ``eta`` (10), ``u`` (2) and ``d`` (3), each a
    ``(batch,)`` tensor -> the 10 rows of ``eta_next``.

    Same equations as :func:`torch_step`; for callers that keep the state as rows, so that nothing is
    stacked, transposed or copied around the step.
    """
    return step(list(eta), list(u), list(d), cfg, _torch_ops())[0]


def torch_step(eta: Any, u: Any, d: Any, cfg: Config) -> Any:
    """Batched torch closed loop: ``eta (batch, 10)``, ``u (batch, 2)``, ``d (batch, 3)`` -> ``(batch, 10)``.

    Same equations as :func:`closed_loop_function`; float32 or float64, autograd-safe.
    """
    import torch

    nxt, _ = _torch_eval(eta, u, d, cfg)
    return torch.stack(nxt, dim=-1)


def torch_signals(eta: Any, u: Any, d: Any, cfg: Config) -> tuple[Any, Any]:
    """Like :func:`torch_step`, also returning the signals ``(batch, len(SIGNALS))``."""
    import torch

    nxt, sig = _torch_eval(eta, u, d, cfg)
    return torch.stack(nxt, dim=-1), torch.stack(sig, dim=-1)
