"""Receding-horizon NMPC through the rPB input ``u``, causal and oracle.

At every step ``t`` the controller measures the full state ``eta_t`` and the
disturbance ``d_t``, solves the exact plant-space NLP of :mod:`ocp.nlp`
(``formulation = "plant"``) over ``cfg.mpc.horizon`` steps, applies
``u_t = m_0 - m_b,t`` (the first optimal modulation, as an offset to the base
controller's ``m_b`` at the measured state) and shifts the primal-dual solution
as the warm start of the next step. The shaft trajectory ``w``, ``tau_m`` over
the horizon, which ``u`` cannot change, is predicted by simulating the closed
loop on the predicted disturbance.

- **causal** (``run_mpc``): the grid voltage predicted from its positive and
  negative sequence, estimated from the measurements up to ``t``
  (:mod:`ocp.grid_predictor`: exact once a fault of constant shape has lasted a
  quarter period, a fit to the samples since an onset or a clearance before
  that), each rotating its own way over the horizon; the measured load torque
  held constant.
- **oracle** (``run_mpc_oracle``): the true future ``d_{t..t+N-1}``; past the end
  of the profile the grid continues as the profile's last event leaves it.

The objective adds ``cfg.mpc.u_weight |u_k|^2`` per step (:mod:`ocp.nlp`): the
loss of ``docs/model.md`` is flat along some directions of ``m`` near rest (the reactive
current costs nothing while ``|i_g| <= i_max``), and without it the warm-started
solutions drift along them; with it the MPC returns ``u = 0``, the base
controller, when nothing is to be gained.

``step_time`` is the wall time of the controller's computation at each step
(prediction + Ipopt), which is what a real-time implementation would have to
fit into the sampling period ``h``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from .closed_loop import K_M, K_MB, K_TAU, closed_loop_function, signals_function, simulate
from .grid_predictor import predict, sequence_estimates
from .nlp import PlantNlp, build_nlp
from .params import Config
from .scenarios import Profile, disturbance

__all__ = ["run_mpc", "run_mpc_oracle", "mpc_rollout"]



def _mpc_nlp(cfg: Config) -> PlantNlp:
    plant_cfg = cfg.replace(ocp=dataclasses.replace(cfg.ocp, formulation="plant"))
    nlp = build_nlp(plant_cfg, cfg.mpc.horizon, max_iter=cfg.mpc.max_iter, warm_start=True,
                    u_weight=cfg.mpc.u_weight)
    assert isinstance(nlp, PlantNlp)
    return nlp


def _shift(v: np.ndarray, width: int) -> np.ndarray:
    """Drop the first step of a per-step vector and repeat the last (the warm start of the next step)."""
    return np.concatenate([v[width:], v[-width:]])


def mpc_rollout(cfg: Config, profile: Profile, eta0: np.ndarray, *, oracle: bool,
                plant_cfg: Config | None = None) -> dict[str, np.ndarray]:
    """Run the NMPC on ``profile`` from ``eta0`` (10,).

    Parameters
    ----------
    cfg : the model the controller predicts with (``cfg.mpc``: horizon, max_iter, u_weight)
    oracle : predict with the true future disturbance instead of the causal prediction
    plant_cfg : the drive it acts on (default ``cfg``)

    Returns
    -------
    The trajectory dict of :func:`ocp.closed_loop.simulate` (``eta`` (T+1, 10), ``u`` (T, 2),
    ``d`` (T, 3), ``signals``) plus ``step_time`` (T,) s, ``solver_success`` (T,) bool and
    ``solver_iterations`` (T,).
    """
    plant = plant_cfg or cfg
    n = cfg.mpc.horizon
    nlp = _mpc_nlp(cfg)
    steps = profile.steps
    d_true = disturbance(profile, plant.drive)
    # causal: the sequence estimates of ocp.grid_predictor, row t from the measurements of steps 0..t only
    # the oracle: the future disturbance of the drive it acts on (its grid may be off the model's V_g, f_grid)
    d_model = disturbance(dataclasses.replace(profile, steps=steps + n), plant.drive) if oracle else \
        sequence_estimates(d_true, cfg)
    f_plant = closed_loop_function(plant)
    f_sig = signals_function(cfg)
    eta = np.zeros((steps + 1, 10))
    eta[0] = np.asarray(eta0, dtype=float).reshape(10)
    u = np.zeros((steps, 2))
    step_time = np.zeros(steps)
    success = np.zeros(steps, dtype=bool)
    iterations = np.zeros(steps, dtype=int)
    x_prev = lam_x = lam_g = None
    for t in range(steps):
        t0 = time.perf_counter()
        d_hat = d_model[t:t + n] if oracle else predict(d_model[t], n, cfg)
        pred = simulate(cfg, eta[t], d_hat)  # shaft prediction (independent of u) and the u = 0 guess
        pe = pred["eta"]
        if x_prev is None:
            x0 = nlp.pack(pred["signals"][:, K_M:K_M + 2], pe[1:])
        else:
            x0 = _shift(x_prev, x_prev.size // n)
        par = nlp.parameters(eta[t], pe[:-1, 0], pe[:-1, 4], pred["signals"][:, K_TAU], d_hat)
        sol, stats, _ = nlp.ipopt.call(x0, par, lam_x, lam_g)
        x = np.asarray(sol["x"]).ravel()
        m0 = x[:2]
        if np.all(np.isfinite(m0)):
            mb = np.asarray(f_sig(eta[t], np.zeros(2), d_true[t])).ravel()[K_MB:K_MB + 2]
            u[t] = m0 - mb
            x_prev = x
            lam_x = _shift(np.asarray(sol["lam_x"]).ravel(), x.size // n)
            lam_g = _shift(np.asarray(sol["lam_g"]).ravel(), np.asarray(sol["lam_g"]).size // n)
        else:  # a failed solve falls back to the base controller and a cold start
            x_prev = lam_x = lam_g = None
        step_time[t] = time.perf_counter() - t0
        success[t] = bool(stats["success"])
        iterations[t] = int(stats.get("iter_count", -1))
        eta[t + 1] = np.asarray(f_plant(eta[t], u[t], d_true[t])).ravel()
    signals = np.asarray(signals_function(plant).map(steps)(eta[:-1].T, u.T, d_true.T)).T
    return {"eta": eta, "u": u, "d": d_true, "signals": signals, "step_time": step_time,
            "solver_success": success, "solver_iterations": iterations}


def run_mpc(cfg: Config, profile: Profile, eta0: np.ndarray, *, plant_cfg: Config | None = None,
            **_: Any) -> dict[str, np.ndarray]:
    """Causal NMPC (grid voltage predicted from its estimated sequences); see :func:`mpc_rollout`."""
    return mpc_rollout(cfg, profile, eta0, oracle=False, plant_cfg=plant_cfg)


def run_mpc_oracle(cfg: Config, profile: Profile, eta0: np.ndarray, *, plant_cfg: Config | None = None,
                   **_: Any) -> dict[str, np.ndarray]:
    """Oracle NMPC (knows the future grid voltage); see :func:`mpc_rollout`."""
    return mpc_rollout(cfg, profile, eta0, oracle=True, plant_cfg=plant_cfg)
