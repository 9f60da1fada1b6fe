"""The full-load operating point: equilibrium of the closed loop in the grid's dq frame.

The closed loop is equivariant under rotations of the alpha-beta plane (R and
L are scalar per axis, the controller works in the frame of ``v_g``), so with
the currents expressed in the frame of ``v_g`` the balanced grid gives a
time-invariant map ``z+ = Rot(-w_g h) F(z, u, d)`` whose fixed point is the
periodic steady state of the alpha-beta loop. :func:`dq_fixed_point` solves
it with Newton (CasADi ``rootfinder``, at most :data:`NEWTON_MAX_ITER` full steps);
:func:`operating_point` starts it from a settled simulation and caches it per config and
per content of the code that computes it (:data:`SOURCES`), :func:`ocp.analysis.linearize.equilibrium`
starts it from :func:`analytic_guess` (no simulation, so unstable gains too).
``operating_point(cfg, load)`` is the steady state at another load, cached per
load; :func:`initial_state` the one a profile starts in.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from .closed_loop import DivergedError, check_envelope, closed_loop_function, simulate
from .frames import rotate_currents
from .params import Config, ConfigError, config_hash
from .scenarios import Profile, balanced, disturbance
from ocp.runtime.stored import cache_dir, damaged, module_digest, note, private_folder, read_record, write_record

__all__ = ["NEWTON_MAX_ITER", "SOURCES", "dq_map_function", "nominal_disturbance", "analytic_guess", "dq_fixed_point",
           "operating_point", "operating_point_path", "initial_state"]

#: the most Newton iterations of :func:`dq_fixed_point` (it converges in about 5 where a steady state exists)
NEWTON_MAX_ITER = 50
#: the code an operating point depends on (:func:`ocp.runtime.stored.module_sources`): part of its cache key
SOURCES = "ocp.model.steady_state"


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

    Full Newton steps, at most :data:`NEWTON_MAX_ITER`: CasADi's line search backtracks without end
    once the map gives NaN (past the torque limit), and printed a warning per evaluation.

    Raises
    ------
    ValueError
        if Newton does not converge (no operating point near ``z0``).
    """
    z = ca.SX.sym("z", 10)
    g = ca.Function("g", [z], [dq_map_function(cfg)(z, ca.DM.zeros(2), ca.DM(nominal_disturbance(cfg))) - z])
    solver = ca.rootfinder("op", "newton", g, {"abstol": 1e-10, "max_iter": NEWTON_MAX_ITER, "error_on_fail": True,
                                               "line_search": False, "show_eval_warnings": False})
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


def operating_point_path(cfg: Config) -> Path:
    """The cache file of the operating point of ``cfg``: keyed by its ``drive`` and ``controller`` sections
    and the content of the code that computes it (:data:`SOURCES`)."""
    key = hashlib.sha256(f"{config_hash(cfg, ('drive', 'controller'))}:{module_digest(SOURCES)}"
                         .encode()).hexdigest()[:16]
    return cache_dir() / f"operating_point_{key}.json"


@lru_cache(maxsize=16)
def _operating_point(cfg: Config) -> tuple[float, ...]:
    path = operating_point_path(cfg)
    record = read_record(path, ("eta",))
    if record is not None:
        eta = record["eta"]
        if isinstance(eta, list) and len(eta) == 10 and all(isinstance(v, (int, float)) and math.isfinite(v)
                                                             for v in eta):
            return tuple(float(v) for v in eta)
        damaged(path, "eta is not 10 finite numbers")
    eta = _solve(cfg)
    try:
        private_folder(path.parent)
        write_record(path, {"eta": eta}, indent=None)
    except OSError as exc:  # a read-only cache: the result is still right, only not kept
        note(f"cannot write {path}: {exc.strerror or exc}; the operating point is not cached")
    return tuple(eta.tolist())


def operating_point(cfg: Config, load: float | None = None) -> np.ndarray:
    """(10,) periodic steady state at grid angle 0 (step 0), balanced grid.

    ``load``: the load torque per unit of ``tau_max`` (default: the drive's ``load_fraction``), in the
    range of ``drive.load_fraction``.

    Raises
    ------
    ConfigError
        for a load outside that range.
    ValueError
        (:class:`~ocp.model.closed_loop.DivergedError` among them) naming the load, when there is no steady
        state at it (e.g. at or past the torque limit ``controller.torque_limit_factor``), after a
        bounded number of Newton iterations.
    """
    if load is not None and load != cfg.drive.load_fraction:
        try:
            cfg = cfg.replace(drive=dataclasses.replace(cfg.drive, load_fraction=float(load)))
        except ConfigError as exc:
            raise ConfigError(f"load = {load} is invalid: {exc}") from None
    try:
        return np.array(_operating_point(cfg))
    except ValueError as exc:
        limit = cfg.controller.torque_limit_factor
        hint = (f" (at or past the torque limit controller.torque_limit_factor = {limit})"
                if cfg.drive.load_fraction >= limit else "")
        raise (DivergedError if isinstance(exc, DivergedError) else ValueError)(f"no steady state at load {cfg.drive.load_fraction:g} tau_max{hint}: {exc}") from None


def initial_state(cfg: Config, profile: Profile) -> np.ndarray:
    """(10,) the state a profile starts in: the steady state of its load (``profile.load``)."""
    return operating_point(cfg, profile.load)
