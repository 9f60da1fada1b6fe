"""Metrics of the compare suite on synthetic trajectories with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from compare.run.metrics import (amplitude_spectrum, current_spectrum, harmonic_content, residual, scenario_metrics,
                             slice_trajectory)
from ocp.model.closed_loop import SIGNALS
from ocp.model.metrics import trajectory_metrics
from ocp.model.params import Config

CFG = Config()
P = CFG.drive


def synthetic(T: int = 1000, v_dc: float = P.v_ref, i_norm: float = 1000.0) -> dict[str, np.ndarray]:
    """A trajectory with constant v_dc and |i_g|, zero signals."""
    eta = np.zeros((T + 1, 10))
    eta[:, 0] = P.w_ref
    eta[:, 1] = v_dc
    eta[:, 2] = i_norm
    return {"eta": eta, "d": np.zeros((T, 3)), "u": np.zeros((T, 2)), "signals": np.zeros((T, len(SIGNALS)))}


def test_violation_of_known_length() -> None:
    tr = synthetic()
    tr["eta"][101:151, 1] = 0.96 * P.v_ref      # 50 steps below the band
    tr["eta"][301:321, 1] = 1.03 * P.v_ref      # 20 steps above it
    tr["eta"][501:511, 1] = 4700.0              # 10 steps below 4800 V (and the band)
    m = scenario_metrics(tr, CFG, None)
    assert m["time_outside_band"] == pytest.approx(80 * P.h)
    assert m["longest_violation"] == pytest.approx(50 * P.h)
    assert m["time_below_v_low"] == pytest.approx(10 * P.h)
    assert m["v_dc_min"] == 4700.0 and m["v_dc_max"] == pytest.approx(1.03 * P.v_ref)


def test_current_excursion_of_known_length() -> None:
    tr = synthetic()
    tr["eta"][201:231, 2] = 1.02 * P.i_max
    tr["eta"][401:406, 2] = 1.2 * P.i_max
    m = scenario_metrics(tr, CFG, None)
    assert m["time_above_i_max"] == pytest.approx(35 * P.h)
    assert m["longest_above_i_max"] == pytest.approx(30 * P.h)
    assert m["i_g_max"] == pytest.approx(1.2 * P.i_max)


def test_known_barrier_cost() -> None:
    # v_dc at 0.95 v_ref: 0.025 below the band; |i_g| at 1.1 i_max: 0.1 above the limit (per unit)
    m = scenario_metrics(synthetic(v_dc=0.95 * P.v_ref, i_norm=1.1 * P.i_max), CFG, None)
    w = CFG.loss
    assert m["loss_nom"] == pytest.approx(w.alpha_nom * 0.05 ** 2)
    assert m["loss_v"] == pytest.approx(w.alpha_v * 0.025 ** 2)
    assert m["loss_i"] == pytest.approx(w.alpha_i * 0.1 ** 2)
    assert m["cost"] == pytest.approx(0.0025 + 6.25 + 10.0)


def test_sine_of_known_peaks_and_thd() -> None:
    t = np.arange(1000) * P.h       # 12.5 grid periods: the half period is cut off
    x = 100 * np.cos(2 * np.pi * 50 * t) + 10 * np.cos(2 * np.pi * 150 * t + 0.3) + 5 * np.sin(2 * np.pi * 550 * t)
    h = harmonic_content(x + 7.0, P.h, P.f_grid)   # a DC offset is not a harmonic
    assert h["peak_50"] == pytest.approx(100.0)
    assert h["peak_150"] == pytest.approx(10.0)
    assert h["peak_550"] == pytest.approx(5.0)
    assert h["peak_250"] == pytest.approx(0.0, abs=1e-9)
    assert h["peak_650"] == pytest.approx(0.0, abs=1e-9)
    assert h["thd"] == pytest.approx(math.sqrt(10 ** 2 + 5 ** 2) / 100)


def test_spectrum_shorter_than_a_period_is_nan() -> None:
    h = harmonic_content(np.ones(40), P.h, P.f_grid)
    assert all(math.isnan(v) for v in h.values())


def test_amplitude_spectrum_dc_and_nyquist() -> None:
    f, a = amplitude_spectrum(3.0 + np.cos(np.pi * np.arange(8)), 0.5)
    assert f[-1] == 1.0 and a[0] == pytest.approx(3.0) and a[-1] == pytest.approx(1.0)


def test_current_spectrum_uses_the_fault_window() -> None:
    tr = synthetic(2000, i_norm=0.0)
    t = np.arange(2001) * P.h
    tr["eta"][:, 3] = 50 * np.sin(2 * np.pi * 50 * t)
    tr["eta"][401:1201, 3] += 20 * np.sin(2 * np.pi * 650 * t[401:1201])  # only during the fault
    s = current_spectrum(tr, CFG, 400, 1200)
    assert s["i_b_peak_50"] == pytest.approx(50.0)
    assert s["i_b_peak_650"] == pytest.approx(20.0)
    assert s["i_b_thd"] == pytest.approx(0.4)
    assert s["i_a_peak_50"] == pytest.approx(0.0, abs=1e-9)


def test_residual_against_base() -> None:
    base = synthetic()
    tr = synthetic()
    assert all(v == 0.0 for v in residual(base, base, CFG, 100).values())
    tr["eta"][300:400, 1] += 40.0       # a transient that decays
    tr["eta"][-80:, 1] += 3.0            # what is left over the last grid period
    r = residual(tr, base, CFG, 200)
    assert r["residual_v_dc_peak"] == pytest.approx(40.0)
    assert r["residual_v_dc"] == pytest.approx(3.0)
    assert r["residual_rel"] == pytest.approx(3.0 / P.v_ref)
    with pytest.raises(ValueError):
        residual(slice_trajectory(tr, 0, 10), base, CFG, 0)


def test_step_time_summary() -> None:
    from ocp.model.metrics import step_time_summary

    st = np.full(100, 50e-6)
    st[-5:] = 1e-3
    m = step_time_summary(st, P.h)
    assert m["step_time_max"] == pytest.approx(1e-3)
    assert step_time_summary(st, P.h, "step_time_c")["step_time_c_p95"] == m["step_time_p95"]
    assert m["step_time_median"] == pytest.approx(50e-6)
    assert m["step_time_ratio"] == pytest.approx(0.2)
    assert 50e-6 <= m["step_time_p95"] <= 1e-3
    assert m["step_time_p95_ratio"] == pytest.approx(m["step_time_p95"] / P.h)


def test_slice_gives_window_metrics() -> None:
    tr = synthetic()
    tr["eta"][101:151, 1] = 0.96 * P.v_ref
    tr["eta"][601:631, 1] = 0.96 * P.v_ref
    assert trajectory_metrics(slice_trajectory(tr, 500, 1000), CFG)["longest_violation"] == pytest.approx(30 * P.h)


def test_scenario_metrics_of_a_known_fault_residual_and_solver() -> None:
    """The spectrum of the fault window, the residual after it and the solver failures, each known."""
    per = P.steps_per_period
    tr = synthetic()
    t = np.arange(101, 901) * P.h                    # the states the fault on steps [100, 900) drives
    tr["eta"][101:901, 2] = 300.0 * np.cos(2 * math.pi * 50 * t) + 20.0 * np.cos(2 * math.pi * 250 * t)
    tr["eta"][910, 1] += 5.0                          # a 5 V peak after the fault ...
    tr["eta"][-per:, 1] += 2.0                        # ... and 2 V left in the last grid period
    tr["solver_success"] = np.arange(1000) % 10 != 0  # one step in ten failed
    m = scenario_metrics(tr, CFG, (100, 900), base=synthetic())
    assert m["i_a_peak_50"] == pytest.approx(300.0) and m["i_a_peak_250"] == pytest.approx(20.0)
    assert m["i_a_peak_150"] == pytest.approx(0.0, abs=1e-9)
    assert m["i_a_thd"] == pytest.approx(20.0 / 300.0)
    assert m["residual_v_dc_peak"] == pytest.approx(5.0) and m["residual_v_dc"] == pytest.approx(2.0)
    assert m["residual_i_g"] == 0.0
    assert m["solver_fail_frac"] == pytest.approx(0.1)
    plain = scenario_metrics(synthetic(), CFG, None)  # no fault, no base, no solver: those keys are left out
    assert not {"i_a_peak_50", "residual_v_dc", "solver_fail_frac"} & set(plain)
