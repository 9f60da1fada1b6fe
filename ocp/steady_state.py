"""The full-load operating point: equilibrium of the closed loop in the grid's dq frame.

The closed loop is equivariant under rotations of the alpha-beta plane (R and
L are scalar per axis, the controller works in the frame of ``v_g``), so with
the currents expressed in the frame of ``v_g`` the balanced grid gives a
time-invariant map ``z+ = Rot(-w_g h) F(z, u, d)`` whose fixed point is the
periodic steady state of the alpha-beta loop. We solve it with Newton
(CasADi ``rootfinder``) from a settled simulation and cache it per config.
"""

from __future__ import annotations

import json
import math
import os
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from .atomic import atomic_write
from .closed_loop import closed_loop_function, simulate
from .params import Config, config_hash
from .scenarios import balanced, disturbance

__all__ = ["dq_map_function", "operating_point", "cache_dir", "rotate_currents"]


def cache_dir() -> Path:
    """Cache folder: ``$AFE_CACHE_DIR`` or ``~/.cache/afe-rpb``."""
    return Path(os.environ.get("AFE_CACHE_DIR", Path.home() / ".cache" / "afe-rpb"))


def rotate_currents(eta: np.ndarray | ca.SX, angle: float) -> np.ndarray | ca.SX:
    """Rotate the grid-current components (indices 2, 3) of a state by ``angle`` rad."""
    c, s = math.cos(angle), math.sin(angle)
    if isinstance(eta, (ca.SX, ca.MX)):
        return ca.vertcat(eta[0:2], c * eta[2] - s * eta[3], s * eta[2] + c * eta[3], eta[4:])
    out = np.array(eta, dtype=float, copy=True)
    out[..., 2], out[..., 3] = c * eta[..., 2] - s * eta[..., 3], s * eta[..., 2] + c * eta[..., 3]
    return out


@lru_cache(maxsize=16)
def dq_map_function(cfg: Config) -> ca.Function:
    """``dq_map(z[10], u_dq[2], d_dq[3]) -> z_next[10]``: the closed loop in the frame of ``v_g``.

    ``z`` is ``eta`` with ``i_g`` in dq coordinates, ``u_dq`` the rPB offset in
    dq, ``d_dq = [tau_l, v_d, v_q]`` (the balanced grid is ``[tau_l, V_g, 0]``).
    """
    z = ca.SX.sym("z", 10)
    u = ca.SX.sym("u", 2)
    d = ca.SX.sym("d", 3)
    nxt = closed_loop_function(cfg)(z, u, d)
    dtheta = 2 * math.pi * cfg.drive.f_grid * cfg.drive.h
    return ca.Function("dq_map", [z, u, d], [rotate_currents(nxt, -dtheta)], ["z", "u", "d"], ["z_next"])


def _initial_guess(cfg: Config) -> np.ndarray:
    p, c = cfg.drive, cfg.controller
    power = p.tau_l * p.w_ref
    i_dc = power / p.v_ref
    return np.array([p.w_ref, p.v_ref, power / p.V_g, 0.0, -(p.tau_l + p.D * p.w_ref) / c.K_Iw,
                     i_dc, 0.0, 0.0, 0.0, i_dc])


def _solve(cfg: Config) -> np.ndarray:
    p = cfg.drive
    settle = 4 * p.steps_per_period * 25
    prof = balanced(settle)
    z0 = simulate(cfg, _initial_guess(cfg), disturbance(prof, p), with_signals=False)["eta"][-1]
    theta_end = 2 * math.pi * p.f_grid * p.h * settle
    z0 = rotate_currents(z0, -theta_end)
    z = ca.SX.sym("z", 10)
    d_nom = ca.DM([p.tau_l, p.V_g, 0.0])
    g = ca.Function("g", [z], [dq_map_function(cfg)(z, ca.DM.zeros(2), d_nom) - z])
    solver = ca.rootfinder("op", "newton", g, {"abstol": 1e-10, "max_iter": 50})
    return np.asarray(solver(z0)).ravel()


@lru_cache(maxsize=16)
def _operating_point(cfg: Config) -> tuple[float, ...]:
    path = cache_dir() / f"operating_point_{config_hash(cfg, ('drive', 'controller'))}.json"
    if path.exists():
        try:
            return tuple(json.loads(path.read_text())["eta"])
        except (ValueError, KeyError):
            pass  # a corrupt cache entry is recomputed and rewritten
    eta = _solve(cfg)
    atomic_write(path, lambda tmp: tmp.write_text(json.dumps({"eta": eta.tolist()})))
    return tuple(eta.tolist())


def operating_point(cfg: Config) -> np.ndarray:
    """(10,) periodic steady state at grid angle 0 (step 0), balanced grid, nominal load."""
    return np.array(_operating_point(cfg))
