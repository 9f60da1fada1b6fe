"""Metrics of the compare suite on top of :func:`ocp.model.metrics.trajectory_metrics`.

Adds what a per-trajectory summary cannot give alone: the spectrum of the
grid current during a fault (peaks at the harmonics the paper discusses and
the THD), the residual against the base controller's trajectory on the same
scenario (the steady-state guarantee of rPB), the computation time per
control step, the longest excursion of ``|i_g|`` above ``i_max``, and where a run passes the protection
limits a drive enforces (``[protection]``: the run is marked as tripped, with the step and the signal).
"""

from __future__ import annotations

import math

import numpy as np

from ocp.model.closed_loop import i_g_norm, m_g_norm
from ocp.model.metrics import STEP_TIME_KEYS, longest_run, step_time_summary, trajectory_metrics
from ocp.model.params import Config

__all__ = ["PEAKS_HZ", "TRIP_KEYS", "protection_trips", "amplitude_spectrum", "harmonic_content", "current_spectrum", "residual",
           "slice_trajectory", "scenario_metrics", "modulation_norm"]

#: frequencies of the peaks reported in paper Section 4, Hz
PEAKS_HZ = (50, 150, 250, 550, 650)


#: the keys of :func:`protection_trips`
TRIP_KEYS = ("tripped", "trip_step", "trip_step_i_g", "trip_step_v_dc")


def protection_trips(traj: dict[str, np.ndarray], cfg: Config) -> dict[str, int | None]:
    """Where a trajectory passes the protection limits of ``cfg.protection`` (a drive would trip there).

    Parameters
    ----------
    traj : trajectory with ``eta`` (T+1, 10): the states at steps 0..T
    cfg : the drive (``i_max``, ``v_ref``) and its protection limits

    Returns
    -------
    ``tripped`` : 1 when a state at steps 1..T passes a limit, else 0;
    ``trip_step_i_g`` : the first step with ``|i_g| > protection.i_trip i_max``, None if none;
    ``trip_step_v_dc`` : the first step with ``v_dc > protection.v_dc_trip v_ref``, None if none;
    ``trip_step`` : the first of the two, None if none.
    """
    p, lim = cfg.drive, cfg.protection
    eta = np.asarray(traj["eta"])[1:]

    def first(over: np.ndarray) -> int | None:
        hits = np.flatnonzero(over)
        return int(hits[0]) + 1 if hits.size else None

    steps = {"trip_step_i_g": first(i_g_norm(eta) > lim.i_trip * p.i_max),
             "trip_step_v_dc": first(eta[:, 1] > lim.v_dc_trip * p.v_ref)}
    hit = [s for s in steps.values() if s is not None]
    return {"tripped": int(bool(hit)), "trip_step": min(hit) if hit else None, **steps}


def amplitude_spectrum(x: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Single-sided amplitude spectrum of a real signal.

    Parameters
    ----------
    x : (n,) samples
    h : sampling period, s

    Returns
    -------
    freqs : (n//2 + 1,) Hz
    amp : (n//2 + 1,) amplitude in the unit of ``x``: a sine of amplitude A on a
        bin gives A there (the DC bin gives the mean).
    """
    x = np.asarray(x, dtype=float)
    n = x.shape[0]
    amp = np.abs(np.fft.rfft(x)) / n
    amp[1:] *= 2.0
    if n % 2 == 0:
        amp[-1] /= 2.0  # the Nyquist bin has no mirror image
    return np.fft.rfftfreq(n, h), amp


def harmonic_content(x: np.ndarray, h: float, f0: float, peaks: tuple[float, ...] = PEAKS_HZ) -> dict[str, float]:
    """Amplitudes at ``peaks`` and the THD of ``x`` over whole periods of ``f0``.

    The signal is cut to the largest whole number of fundamental periods so
    that every harmonic of ``f0`` falls on a bin (no leakage).

    Parameters
    ----------
    x : (n,) samples, at least one period of ``f0``
    h : sampling period, s
    f0 : fundamental, Hz

    Returns
    -------
    ``peak_<f>`` : amplitude at f Hz (unit of ``x``) for each of ``peaks``;
    ``thd`` : ``sqrt(sum_{k>=2} A_{k f0}^2) / A_{f0}`` over the harmonics below Nyquist.
    NaN everywhere when ``x`` is shorter than one period.
    """
    per = int(round(1.0 / (f0 * h)))
    n = (len(x) // per) * per
    if n == 0:
        return {**{f"peak_{int(f)}": math.nan for f in peaks}, "thd": math.nan}
    freqs, amp = amplitude_spectrum(np.asarray(x, dtype=float)[:n], h)
    df = freqs[1]
    out = {f"peak_{int(f)}": float(amp[int(round(f / df))]) if f / df < len(amp) else math.nan for f in peaks}
    step = n // per  # bins per harmonic
    fund = amp[step]
    harm = amp[2 * step::step]
    out["thd"] = float(np.sqrt(np.sum(harm ** 2)) / fund) if fund > 0 else math.nan
    return out


def current_spectrum(traj: dict[str, np.ndarray], cfg: Config, start: int, end: int) -> dict[str, float]:
    """Harmonic content of ``i_g`` alpha and beta while a fault is active on steps ``[start, end)``.

    Uses the states ``eta[start+1 .. end]``, the ones the faulted grid drives.
    Keys are ``i_a_peak_50``, ..., ``i_a_thd``, ``i_b_...``; amplitudes in A.
    """
    seg = traj["eta"][start + 1:end + 1]
    p = cfg.drive
    out = {}
    for name, k in (("i_a", 2), ("i_b", 3)):
        for key, val in harmonic_content(seg[:, k], p.h, p.f_grid).items():
            out[f"{name}_{key}"] = val
    return out


def residual(traj: dict[str, np.ndarray], base: dict[str, np.ndarray], cfg: Config, after: int) -> dict[str, float]:
    """Distance to the base trajectory after step ``after`` (the end of the last fault).

    Returns
    -------
    ``residual_v_dc_peak`` : max ``|v_dc - v_dc_base|`` after ``after``, V;
    ``residual_v_dc`` : the same over the last grid period of the horizon, V;
    ``residual_i_g`` : max ``|i_g - i_g_base|`` (vector norm) over the last grid period, A;
    ``residual_rel`` : max over states of ``|eta - eta_base| / max|eta_base|`` over the
    last grid period (dimensionless). Zero for the base controller itself.
    """
    eta, ref = traj["eta"], base["eta"]
    if eta.shape != ref.shape:
        raise ValueError(f"trajectory {eta.shape} and base {ref.shape} differ in shape")
    diff = eta - ref
    last = slice(max(eta.shape[0] - cfg.drive.steps_per_period, after + 1), None)
    scale = np.maximum(np.abs(ref).max(axis=0), 1e-12)
    return {
        "residual_v_dc_peak": float(np.abs(diff[after + 1:, 1]).max()),
        "residual_v_dc": float(np.abs(diff[last, 1]).max()),
        "residual_i_g": float(i_g_norm(diff[last]).max()),
        "residual_rel": float((np.abs(diff[last]) / scale).max()),
    }


def slice_trajectory(traj: dict[str, np.ndarray], a: int, b: int) -> dict[str, np.ndarray]:
    """The part of a trajectory on steps ``[a, b)``: ``eta[a..b]``, ``d``/``u``/``signals[a..b-1]``.

    Feeding it to :func:`ocp.model.metrics.trajectory_metrics` gives the figures of
    the states ``eta[a+1..b]``, i.e. of a fault window.
    """
    out = {"eta": traj["eta"][a:b + 1]}
    for k in ("d", "u", "signals", *STEP_TIME_KEYS):
        if k in traj:
            out[k] = traj[k][a:b]
    return out


def modulation_norm(traj: dict[str, np.ndarray]) -> np.ndarray:
    """(T,) ``|m_g|`` after saturation, from the signals."""
    return m_g_norm(traj["signals"])


def scenario_metrics(traj: dict[str, np.ndarray], cfg: Config, fault: tuple[int, int] | None,
                     base: dict[str, np.ndarray] | None = None, after: int | None = None) -> dict[str, float]:
    """All metrics of the suite for one controller on one scenario.

    Parameters
    ----------
    traj : trajectory of :func:`ocp.model.closed_loop.simulate` (plus ``step_time`` (T,) s if any)
    cfg : the drive the trajectory ran on (bands, limits, step)
    fault : ``(start, end)`` steps of the fault whose current spectrum is reported, or None
    base : the base controller's trajectory on the same scenario, for the residual
    after : step after which the residual is measured (default: the fault end)

    Returns
    -------
    The keys of :func:`ocp.model.metrics.trajectory_metrics`, plus ``longest_above_i_max`` (s), the trip keys
    of :func:`protection_trips`,
    the spectrum keys of :func:`current_spectrum`, the residual keys of :func:`residual`
    and the keys of :func:`ocp.model.metrics.step_time_summary` of each series of
    :data:`ocp.model.metrics.STEP_TIME_KEYS` the trajectory has; ``solver_fail_frac``, the share of
    steps whose online solve failed, and ``solver_failures``, their number, where the trajectory
    has ``solver_success`` (T,).
    Keys that do not apply are left out.
    """
    p = cfg.drive
    out = trajectory_metrics(traj, cfg)
    i_norm = i_g_norm(traj["eta"][1:])
    out["longest_above_i_max"] = float(longest_run(i_norm > p.i_max) * p.h)
    out.update(protection_trips(traj, cfg))
    if fault is not None:
        out.update(current_spectrum(traj, cfg, *fault))
    if base is not None:
        end = after if after is not None else (fault[1] if fault is not None else 0)
        out.update(residual(traj, base, cfg, end))
    for key in STEP_TIME_KEYS:
        if key in traj and np.size(traj[key]):
            out.update(step_time_summary(traj[key], p.h, key))
    if "solver_success" in traj:  # online optimisers (MPC) report each step's solve
        out["solver_fail_frac"] = float(1.0 - np.mean(traj["solver_success"]))
        out["solver_failures"] = int(np.sum(~np.asarray(traj["solver_success"], dtype=bool)))
    return out
