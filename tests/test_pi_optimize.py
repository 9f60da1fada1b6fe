"""Fault-tuned PI gains (``afe tune --optimize``): the stability gate, exact gradients, the CLI."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from afe.cli import main
from ocp.analysis import pi_optimize
from ocp.model.closed_loop import simulate
from ocp.model.metrics import trajectory_metrics
from ocp.model.params import Config, ScenarioParams, load_config
from ocp.analysis.pi_optimize import OptimizeSettings, TUNED, admissible, batch_cost, gains_at, margin_rows, optimize_gains
from ocp.analysis.tuning import analyse
from ocp.model.scenarios import disturbance, fault_set
from ocp.model.steady_state import operating_point


@pytest.fixture(scope="module")
def short() -> Config:
    """The preset with 240-step training faults (so a rollout is cheap)."""
    return Config(scenarios=ScenarioParams(horizon=240, fault_start=40, fault_length=120, fault_jitter=8))


@pytest.mark.parametrize("gain, factor, loop, what", [
    ("K_Iv", 200.0, "dc", "unstable"),          # an eigenvalue outside the unit circle
    ("K_Pi", 8.0, "current", "unstable"),
    ("K_Iv", 60.0, "dc", "phase margin"),       # stable, but marginal (PM 14 deg)
    ("K_Pi", 5.0, "current", "phase margin"),   # PM 21 deg
])
def test_planted_candidates_refused_by_name(cfg, gain, factor, loop, what):
    c = cfg.controller
    reasons = admissible(cfg.replace(controller=replace(c, **{gain: getattr(c, gain) * factor})))
    assert any(r.startswith(f"{loop} loop {what}") for r in reasons), reasons


def test_paper_gains_admissible(cfg):
    assert admissible(cfg) == []


def test_slower_step_refused_by_name(cfg):
    """The nominal step responses are kept: a halved speed P gain overshoots more than the paper's + 5 points."""
    ref = margin_rows(analyse(cfg).report)
    slow = cfg.replace(controller=replace(cfg.controller, K_Pw=0.5 * cfg.controller.K_Pw))
    assert admissible(slow) == []  # stable, with margin
    reasons = admissible(slow, steps=(ref, 5.0, 1.25))
    assert any(r.startswith("speed loop step") for r in reasons), reasons
    assert admissible(cfg, steps=(ref, 5.0, 1.25)) == []


def test_default_loops_leave_the_speed_pi_alone():
    assert OptimizeSettings().names == ("K_Pv", "K_Iv", "w_e", "w_f", "K_Pi", "K_Ii")
    assert OptimizeSettings(loops=("speed",), feedforward=True).names == ("K_Pw", "K_Iw", "K_ff")
    with pytest.raises(ValueError, match="loops"):
        OptimizeSettings(loops=("dc", "curent"))


def test_gradient_matches_finite_difference_and_simulate(short):
    profiles = fault_set(short, "train")[:2]
    d = np.hstack([disturbance(p, short.drive).T for p in profiles])
    eta0 = operating_point(short)
    f = batch_cost(short, TUNED, short.scenarios.horizon, 2)
    theta = np.full(len(TUNED), 0.1)
    costs, jac = (np.asarray(x) for x in f(theta, d, eta0))
    # the cost is the one of ocp.model.metrics on the CasADi simulation with the same gains
    tuned = short.replace(controller=gains_at(short.controller, TUNED, theta))
    ref = trajectory_metrics(simulate(tuned, eta0, disturbance(profiles[1], short.drive)), tuned)
    assert costs[0, 1] == pytest.approx(ref["cost"], rel=1e-12)
    k, eps = TUNED.index("K_Pv"), 1e-6
    up = theta.copy()
    up[k] += eps
    fd = (np.asarray(f(up, d, eta0)[0]) - costs) / eps
    assert jac.reshape(2, 3, len(TUNED))[:, :, k] == pytest.approx(fd.T, rel=1e-3, abs=1e-12)


def test_optimizer_refuses_a_planted_unstable_step(short, monkeypatch):
    """A step onto an unstable candidate is halved towards the last accepted point, then refused."""
    names = OptimizeSettings().names
    planted = np.zeros(len(names))
    planted[names.index("K_Iv")] = 8 * math.log(200.0)  # three halvings leave K_Iv x 200: the DC loop is unstable
    monkeypatch.setattr(pi_optimize._Adam, "step", lambda self, grad: planted)
    res = optimize_gains(short, OptimizeSettings(iterations=1, n_faults=2))
    assert any(r.startswith("dc loop unstable") for r in res.history[0]["refused"])
    assert res.history[0]["lr"] == pytest.approx(0.5 * OptimizeSettings().lr)
    assert np.array_equal(res.theta, np.zeros(len(names)))  # the start: the only accepted point
    assert admissible(short.replace(controller=res.controller)) == []


@pytest.mark.slow
def test_optimize_cli_deterministic_and_checked(tmp_path):
    args = ["tune", "--optimize", "--iterations", "3", "--faults", "4", "--no-plots"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    a, b = ((tmp_path / x / "gains.toml").read_text() for x in "ab")
    assert a == b
    assert main(["tune", "--check", str(tmp_path / "a" / "gains.toml")]) == 0
    s = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert s["costs_after"]["train_cost"] < s["costs_before"]["train_cost"]
    assert all(m["phase_margin_deg"] >= 30 for m in s["margins_after"].values())
    assert load_config(tmp_path / "a" / "gains.toml").controller.K_ff == 0.0


def test_settings_validated():
    with pytest.raises(ValueError, match="n_faults"):
        OptimizeSettings(n_faults=0)
    with pytest.raises(ValueError, match="pm_min"):
        OptimizeSettings(pm_min=-1.0)
