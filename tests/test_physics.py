"""Physical invariants of the benchmark and the paper's baseline."""

import dataclasses

import numpy as np
import pytest

from ocp.model.backends import NUMPY
from ocp.model.closed_loop import SIGNALS, simulate
from ocp.model.frames import rotate_currents
from ocp.model.metrics import trajectory_metrics
from ocp.model.per_unit import state_scale
from ocp.model.plant import plant_step
from ocp.model.scenarios import Profile, balanced, clarke, disturbance, grid_voltage, phase_drop
from ocp.model.scenarios import test_profile as paper_profile


def test_steady_state_at_full_load(cfg, eta0):
    p = cfg.drive
    r = simulate(cfg, eta0, disturbance(balanced(p.steps_per_period), p))
    # periodic: one grid period brings the state back
    assert np.abs(r["eta"][-1] - eta0).max() < 1e-6
    assert abs(eta0[1] - 5000.0) < 0.1
    assert abs(eta0[0] - 125.66) < 1e-3
    v = r["d"][:, 1:]
    i = r["eta"][:-1, 2:4]
    q = v[:, 1] * i[:, 0] - v[:, 0] * i[:, 1]
    s = np.hypot(*v.T) * np.hypot(*i.T)
    assert np.all(np.abs(q) < 0.01 * s)
    # near the operating point of docs/model.md
    assert abs(np.hypot(eta0[2], eta0[3]) - 1778) < 5
    assert abs(eta0[5] - 1120) < 5


def test_power_balance_at_steady_state(cfg, eta0):
    """Grid power = motor power + copper, DC-link and shaft losses (period average)."""
    p = cfg.drive
    r = simulate(cfg, eta0, disturbance(balanced(p.steps_per_period), p))
    eta, d, s = r["eta"][:-1], r["d"], r["signals"]
    tau_m = s[:, SIGNALS.index("tau_m")]
    p_grid = np.mean(d[:, 1] * eta[:, 2] + d[:, 2] * eta[:, 3])
    p_motor = np.mean(tau_m * eta[:, 0])
    losses = np.mean(p.R * (eta[:, 2] ** 2 + eta[:, 3] ** 2) + p.G * eta[:, 1] ** 2)
    assert p_motor == pytest.approx(p.tau_l * p.w_ref + p.D * p.w_ref ** 2, rel=1e-9)
    # forward Euler: over a period, sum i_t'(i_t+1 - i_t) = -sum |i_t+1 - i_t|^2 / 2, not 0, so
    # the stored-energy terms leave -L/(2h) mean|di|^2 - C/(2h) mean(dv)^2 (37.6 kW here, 0.7 %)
    euler = -(p.L * np.mean(np.sum(np.diff(r["eta"][:, 2:4], axis=0) ** 2, axis=1))
              + p.C * np.mean(np.diff(r["eta"][:, 1]) ** 2)) / (2 * p.h)
    assert p_grid == pytest.approx(p_motor + losses + euler, rel=1e-9)
    assert abs(euler) < 0.01 * p_grid


def test_converter_conserves_energy(cfg):
    """The m_g terms move v_dc m'i of power from the AC side to the DC side, exactly."""
    p = cfg.drive
    rng = np.random.default_rng(3)
    x = [rng.uniform(100, 130, 50), rng.uniform(4000, 6000, 50), rng.normal(0, 1500, 50),
         rng.normal(0, 1500, 50)]
    m = [rng.normal(0, 0.4, 50), rng.normal(0, 0.4, 50)]
    dist = [np.full(50, p.tau_l), rng.normal(0, 2000, 50), rng.normal(0, 2000, 50)]
    tau = rng.normal(0, 4e4, 50)
    with_m = plant_step(*x, tau, *m, *dist, p)
    no_m = plant_step(*x, tau, 0 * m[0], 0 * m[1], *dist, p)
    p_dc = p.C * x[1] * (with_m[1] - no_m[1]) / p.h
    p_ac = p.L * (x[2] * (with_m[2] - no_m[2]) + x[3] * (with_m[3] - no_m[3])) / p.h
    assert np.allclose(p_dc + p_ac, 0.0, atol=1e-6 * np.abs(p_dc).max())
    assert np.abs(p_dc).max() > 1e6  # and the converter does move power (MW) in these states


def test_clarke_is_power_invariant():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(100, 3))
    i = rng.normal(size=(100, 3))
    i -= i.mean(axis=1, keepdims=True)  # no zero-sequence current (three-wire system)
    assert np.allclose((v * i).sum(1), (clarke(v) * clarke(i)).sum(1))


def test_phase_loss_norm_range(cfg):
    p = cfg.drive
    fine = dataclasses.replace(p, h=1e-6)  # sample finely enough to hit the extremes
    n = np.hypot(*grid_voltage(phase_drop(20_000, 0, 20_000, 1.0), fine).T)
    assert n.min() == pytest.approx(1050.0, rel=1e-3)
    assert n.max() == pytest.approx(3150.0, rel=1e-3)
    # the norm oscillates at twice the grid frequency: 100 Hz
    spec = np.abs(np.fft.rfft(n - n.mean()))
    freq = np.fft.rfftfreq(n.size, fine.h)
    assert freq[spec.argmax()] == pytest.approx(100.0, abs=1.0)
    balanced_norm = np.hypot(*grid_voltage(balanced(400), p).T)
    assert np.allclose(balanced_norm, p.V_g)


@pytest.fixture(scope="module")
def baseline(cfg, eta0):
    faults = paper_profile(cfg).faults
    return simulate(cfg, eta0, disturbance(Profile(60_000, faults), cfg.drive))


def test_baseline_first_fault(cfg, baseline):
    p = cfg.drive
    v = baseline["eta"][:, 1]
    first = v[300:4000]
    assert first.min() < 4800.0
    outside = (first < p.v_min) | (first > p.v_max)
    assert outside.sum() * p.h > 0.3
    w = baseline["eta"][:, 0]
    drop = 100 * (w[0] - w[:4000].min()) / w[0]
    assert 0.05 < drop < 0.2  # paper: "at most 0.1 %"


def test_baseline_second_fault_dips_near_band(cfg, baseline):
    p = cfg.drive
    second = baseline["eta"][8060:12000, 1]
    assert second.min() < p.v_ref - 100.0          # it dips
    assert second.min() > 0.96 * p.v_ref           # but stays near the band
    assert ((second < p.v_min).sum() * p.h) < 0.3  # far shorter than the first fault


def test_baseline_returns_to_operating_point(cfg, eta0, baseline):
    p = cfg.drive
    eta = baseline["eta"]
    scale = state_scale(cfg)

    def residual(k: int) -> float:
        ref = rotate_currents(eta0, p.w_grid * p.h * k)
        return float((np.abs(eta[k] - ref) / scale).max())

    between = [residual(k) for k in (2300, 4000, 6000, 8059)]
    assert all(a > b for a, b in zip(between, between[1:]))  # monotone recovery between faults
    assert residual(8059) < 0.05  # 0.028 measured: the slow speed integrator (0.16 Hz loop)
    assert residual(60_000) < 1e-3  # 3.6e-4 measured 15 s in, the speed integrator again


def test_metrics_of_baseline(cfg, eta0):
    m = trajectory_metrics(simulate(cfg, eta0, disturbance(paper_profile(cfg), cfg.drive)), cfg)
    assert m["v_dc_min"] < 4800.0
    assert m["longest_violation"] > 0.3
    assert m["i_g_max"] > cfg.drive.i_max
    assert m["cost"] == pytest.approx(m["loss_nom"] + m["loss_v"] + m["loss_i"])
