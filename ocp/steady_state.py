"""The full-load operating point: equilibrium of the closed loop in the grid's dq frame.

The closed loop is equivariant under rotations of the alpha-beta plane (R and
L are scalar per axis, the controller works in the frame of ``v_g``), so with
the currents expressed in the frame of ``v_g`` the balanced grid gives a
time-invariant map ``z+ = Rot(-w_g h) F(z, u, d)`` whose fixed point is the
periodic steady state of the alpha-beta loop. :func:`dq_fixed_point` solves
it with Newton (CasADi ``rootfinder``); :func:`operating_point` starts it from
a settled simulation and caches it per config, :func:`ocp.linearize.equilibrium`
starts it from :func:`analytic_guess` (no simulation, so unstable gains too).
``operating_point(cfg, load)`` is the steady state at another load, cached per
load; :func:`initial_state` the one a profile starts in.
"""

from __future__ import annotations

import dataclasses
import math
import os
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from . import jsonio
from .atomic import atomic_write
from .closed_loop import DivergedError, check_envelope, closed_loop_function, simulate
from .frames import rotate_currents
from .params import Config, ConfigError, config_hash
from .scenarios import Profile, balanced, disturbance
from .stored import damaged, read_record

__all__ = ["dq_map_function", "nominal_disturbance", "analytic_guess", "dq_fixed_point", "operating_point",
           "initial_state", "cache_dir"]


def cache_dir() -> Path:
    """Cache folder: ``$AFE_CACHE_DIR`` or ``~/.cache/afe-rpb``."""
    return Path(os.environ.get("AFE_CACHE_DIR", Path.home() / ".cache" / "afe-rpb"))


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
    dtheta = cfg.drive.w_grid * cfg.drive.h
    return ca.Function("dq_map", [z, u, d], [rotate_currents(nxt, -dtheta)], ["z", "u", "d"], ["z_next"])


def nominal_disturbance(cfg: Config) -> np.ndarray:
    """(3,) ``d_dq = [tau_l, V_g, 0]`` of the balanced grid at nominal load (N m, V, V)."""
    p = cfg.drive
    return np.array([p.tau_l, p.V_g, 0.0])


def analytic_guess(cfg: Config) -> np.ndarray:
    """(10,) analytic steady state of the continuous-time loop (currents in dq): a Newton start."""
    p, c = cfg.drive, cfg.controller
    power = p.tau_l * p.w_ref
    i_d = power / p.V_g
    # the integrators supply the torque and the cross-coupling voltage w_g L i_d
    xi_q = -p.w_grid * p.L * i_d / abs(c.K_Ii)
    return np.array([p.w_ref, p.v_ref, i_d, 0.0, -(p.tau_l + p.D * p.w_ref) / c.K_Iw,
                     power / p.v_ref, 0.0, xi_q, 0.0, power / p.v_ref])


def dq_fixed_point(cfg: Config, z0: np.ndarray) -> np.ndarray:
    """(10,) fixed point of the dq map (balanced grid, nominal load, ``u = 0``) by Newton from ``z0`` (10,).

    Raises
    ------
    ValueError
        if Newton does not converge (no operating point near ``z0``).
    """
    z = ca.SX.sym("z", 10)
    g = ca.Function("g", [z], [dq_map_function(cfg)(z, ca.DM.zeros(2), ca.DM(nominal_disturbance(cfg))) - z])
    solver = ca.rootfinder("op", "newton", g, {"abstol": 1e-10, "max_iter": 50, "error_on_fail": True})
    try:
        zs = np.asarray(solver(z0)).ravel()
    except RuntimeError as exc:
        raise ValueError(f"no operating point found near the nominal one (Newton failed: {exc})") from None
    if not np.all(np.isfinite(zs)):
        raise ValueError("no operating point found near the nominal one (Newton gave non-finite values)")
    return zs


def _solve(cfg: Config) -> np.ndarray:
    p = cfg.drive
    settle = 4 * p.steps_per_period * 25
    start = analytic_guess(cfg)
    start[7] = 0.0  # the settling run starts with the current integrators empty
    try:
        z0 = simulate(cfg, start, disturbance(balanced(settle), p), with_signals=False)["eta"][-1]
    except DivergedError as exc:
        raise DivergedError(f"no operating point: settling from the initial guess, {exc}") from None
    z = dq_fixed_point(cfg, rotate_currents(z0, -p.w_grid * p.h * settle))
    try:
        check_envelope(cfg, z[None, :])
    except DivergedError as exc:
        raise DivergedError(f"no operating point: the Newton iteration ended at an unphysical state ({exc})") from None
    return z


@lru_cache(maxsize=16)
def _operating_point(cfg: Config) -> tuple[float, ...]:
    path = cache_dir() / f"operating_point_{config_hash(cfg, ('drive', 'controller'))}.json"
    record = read_record(path, ("eta",))
    if record is not None:
        eta = record["eta"]
        if isinstance(eta, list) and len(eta) == 10 and all(isinstance(v, (int, float)) and math.isfinite(v)
                                                             for v in eta):
            return tuple(float(v) for v in eta)
        damaged(path, "eta is not 10 finite numbers")
    eta = _solve(cfg)
    atomic_write(path, lambda tmp: tmp.write_text(jsonio.dumps({"eta": eta})))
    return tuple(eta.tolist())


def operating_point(cfg: Config, load: float | None = None) -> np.ndarray:
    """(10,) periodic steady state at grid angle 0 (step 0), balanced grid.

    ``load``: the load torque per unit of ``tau_max`` (default: the drive's ``load_fraction``).
    """
    if load is not None and load != cfg.drive.load_fraction:
        if not 0.0 <= load <= cfg.controller.torque_limit_factor:
            raise ConfigError(f"load = {load} is invalid: must be in [0, controller.torque_limit_factor = "
                              f"{cfg.controller.torque_limit_factor}] (per unit of tau_max)")
        cfg = cfg.replace(drive=dataclasses.replace(cfg.drive, load_fraction=float(load)))
    return np.array(_operating_point(cfg))


def initial_state(cfg: Config, profile: Profile) -> np.ndarray:
    """(10,) the state a profile starts in: the steady state of its load (``profile.load``)."""
    return operating_point(cfg, profile.load)
