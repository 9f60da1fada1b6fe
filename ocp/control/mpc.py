"""Receding-horizon NMPC through the rPB input ``u``, causal and oracle.

At every step ``t`` the controller measures the full state ``eta_t`` and the
disturbance ``d_t``, solves the exact plant-space NLP of :mod:`ocp.optimal.nlp`
(``formulation = "plant"``) over ``cfg.mpc.horizon`` steps, applies
``u_t = m_0 - m_b,t`` (the first optimal modulation, as an offset to the base
controller's ``m_b`` at the measured state) and shifts the primal-dual solution
as the warm start of the next step. The shaft trajectory ``w``, ``tau_m`` over
the horizon, which ``u`` cannot change, is predicted by simulating the closed
loop on the predicted disturbance.

- **causal** (``make_mpc``): the grid voltage predicted from its sequences (the
  fundamental's positive and negative sequence and the harmonics of
  ``predictor.harmonics``), estimated from the measurements up to ``t``
  (:mod:`ocp.control.grid_predictor`: exact once a fault of constant shape has lasted a
  half period, a fit of the fundamental to the samples since an onset or a clearance
  before that), each rotating by its order over the horizon; the measured load
  torque held constant.
- **oracle** (``make_mpc_oracle``): the true future ``d_{t..t+N-1}``; past the end
  of the profile the grid continues as the profile's last event leaves it.

The objective adds ``cfg.mpc.u_weight |u_k|^2`` per step (:mod:`ocp.optimal.nlp`): the
loss of ``docs/model.md`` is flat along some directions of ``m`` near rest (the reactive
current costs nothing while ``|i_g| <= i_max``), and without it the warm-started
solutions drift along them; with it the MPC returns ``u = 0``, the base
controller, when nothing is to be gained.

The driver (:mod:`ocp.control.driver`) times each step (prediction + Ipopt):
what a real-time implementation would have to fit into the sampling period ``h``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ocp.model.closed_loop import K_M, K_MB, K_TAU, signals_function, simulate
from ocp.model.params import Config
from ocp.model.scenarios import Profile, disturbance
from ocp.optimal.nlp import PlantNlp, build_nlp

from .grid_predictor import predict, synchronised

__all__ = ["Mpc", "make_mpc", "make_mpc_oracle"]


def _mpc_nlp(cfg: Config) -> PlantNlp:
    plant_cfg = cfg.replace(ocp=dataclasses.replace(cfg.ocp, formulation="plant"))
    nlp = build_nlp(plant_cfg, cfg.mpc.horizon, max_iter=cfg.mpc.max_iter, warm_start=True,
                    u_weight=cfg.mpc.u_weight)
    assert isinstance(nlp, PlantNlp)
    return nlp


def _shift(v: np.ndarray, width: int) -> np.ndarray:
    """Drop the first step of a per-step vector and repeat the last (the warm start of the next step)."""
    return np.concatenate([v[width:], v[-width:]])


class Mpc:
    """The Ipopt NMPC as a controller (:class:`ocp.control.protocol.Controller`).

    Parameters
    ----------
    cfg : the model it predicts with (``cfg.mpc``: horizon, max_iter, u_weight)
    oracle : predict with the true future disturbance of the drive it acts on instead of the causal prediction
    """

    cascade = None
    in_c = False

    def __init__(self, cfg: Config, oracle: bool):
        self.cfg, self.oracle = cfg, oracle
        self._nlp = _mpc_nlp(cfg)
        self._sig = signals_function(cfg)

    def reset(self, eta0: np.ndarray, profile: Profile, plant: Config) -> None:
        """A cold start; the oracle reads the future of ``plant``'s disturbance (its grid may be off the model's
        V_g, f_grid), the causal controller starts its sequence estimator
        (synchronised to the grid before the start)."""
        n = self.cfg.mpc.horizon
        self._future = disturbance(dataclasses.replace(profile, steps=profile.steps + n), plant.drive) \
            if self.oracle else None
        self._estimator = synchronised(self.cfg, profile, plant.drive)
        self._x = self._lam_x = self._lam_g = None
        self._success = np.zeros(profile.steps, dtype=bool)
        self._iterations = np.zeros(profile.steps, dtype=int)
        self._t = 0

    def step(self, eta: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Solve the NLP from the measured state (warm-started by the shifted last solution) and return
        ``u = m_0 - m_b``; a failed solve returns 0 (the base controller) and cold-starts the next one."""
        cfg, nlp, n, t = self.cfg, self._nlp, self.cfg.mpc.horizon, self._t
        self._t += 1
        seq = self._estimator.update(d)
        d_hat = self._future[t:t + n] if self.oracle else predict(seq, n, cfg)
        pred = simulate(cfg, eta, d_hat)  # shaft prediction (independent of u) and the u = 0 guess
        pe = pred["eta"]
        x0 = nlp.pack(pred["signals"][:, K_M:K_M + 2], pe[1:]) if self._x is None else _shift(self._x, self._x.size // n)
        par = nlp.parameters(eta, pe[:-1, 0], pe[:-1, 4], pred["signals"][:, K_TAU], d_hat)
        sol, stats, _ = nlp.ipopt.call(x0, par, self._lam_x, self._lam_g)
        self._success[t] = bool(stats["success"])
        self._iterations[t] = int(stats.get("iter_count", -1))
        x = np.asarray(sol["x"]).ravel()
        if not np.all(np.isfinite(x[:2])):  # a failed solve falls back to the base controller and a cold start
            self._x = self._lam_x = self._lam_g = None
            return np.zeros(2)
        self._x = x
        self._lam_x = _shift(np.asarray(sol["lam_x"]).ravel(), x.size // n)
        self._lam_g = _shift(np.asarray(sol["lam_g"]).ravel(), np.asarray(sol["lam_g"]).size // n)
        mb = np.asarray(self._sig(eta, np.zeros(2), d)).ravel()[K_MB:K_MB + 2]
        return x[:2] - mb

    def record(self) -> dict[str, np.ndarray]:
        """``solver_success`` (T,) bool and ``solver_iterations`` (T,) of Ipopt at each step."""
        return {"solver_success": self._success, "solver_iterations": self._iterations}


def make_mpc(cfg: Config, **_: Any) -> Mpc:
    """Causal NMPC (grid voltage predicted from its estimated sequences)."""
    return Mpc(cfg, oracle=False)


def make_mpc_oracle(cfg: Config, **_: Any) -> Mpc:
    """Oracle NMPC (knows the future grid voltage)."""
    return Mpc(cfg, oracle=True)
