"""The classical baselines pi-ff, pi-tuned and pi-tuned-ff: runners, shipped gains, the gap-to-bound claim."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from afe.cli import main
from compare.run import controllers as registry
from compare.report.claims import CLAIMS, Evidence, check, gap_closed
from ocp.model.closed_loop import simulate
from ocp.model.params import Config
from ocp.analysis.pi_optimize import admissible
from ocp.control.cascades import TUNED, TUNED_FF, gains_file
from ocp.model.scenarios import balanced, disturbance, phase_drop
from ocp.model.steady_state import operating_point

FAULT = phase_drop(600, 100, 500, 1.0)


def test_pi_ff_is_the_cascade_with_the_feedforward(cfg, eta0):
    traj = registry.runner("pi-ff")(cfg, FAULT, eta0)
    on = cfg.replace(controller=replace(cfg.controller, K_ff=1.0))
    ref = simulate(on, operating_point(on), disturbance(FAULT, on.drive))
    assert np.array_equal(traj["eta"], ref["eta"])
    assert traj["step_time"].shape == (FAULT.steps,) and np.all(traj["step_time"] > 0)
    assert not np.array_equal(traj["eta"], simulate(cfg, eta0, disturbance(FAULT, cfg.drive))["eta"])


@pytest.mark.parametrize("name", ["pi-ff", "pi-tuned", "pi-tuned-ff"])
def test_a_partial_load_run_starts_settled_at_that_load(cfg, name):
    """Before the fault of a 30 %-load profile the drive sits in that load's steady state (a start from the
    full-load state would swing the current and v_dc before anything happens)."""
    prof = phase_drop(400, 300, 380, 1.0, load=0.3)
    eta = registry.runner(name)(cfg, prof, None)["eta"][:300]
    i_g = np.hypot(eta[:, 2], eta[:, 3])
    assert np.ptp(eta[:, 1]) < 0.1 and np.ptp(i_g) < 0.01 * i_g.mean()
    full = np.hypot(*operating_point(cfg)[2:4])
    assert i_g.mean() == pytest.approx(0.3 * full, rel=0.1)  # the load's current, not the full load's


@pytest.mark.parametrize("path", [TUNED, TUNED_FF], ids=["pi-tuned", "pi-tuned-ff"])
def test_shipped_gains_accepted_and_start_settled(cfg, path):
    assert main(["tune", "--check", str(path)]) == 0
    tuned = cfg.replace(controller=gains_file(path))
    assert admissible(tuned) == []
    run = registry.runner("pi-tuned")(cfg, balanced(400), None, gains=path)
    assert np.allclose(run["eta"][-1, :2], run["eta"][0, :2], rtol=1e-9)  # w and v_dc stay put
    assert run["eta"][0, 1] == pytest.approx(cfg.drive.v_ref, rel=1e-6)


def test_tuned_runners_use_the_plant_of_the_scenario(cfg, eta0):
    plant = cfg.replace(drive=replace(cfg.drive, C=0.8 * cfg.drive.C))
    a = registry.runner("pi-tuned-ff")(cfg, FAULT, eta0, plant_cfg=plant)
    b = registry.runner("pi-tuned-ff")(cfg, FAULT, eta0)
    tuned = plant.replace(controller=gains_file(TUNED_FF))
    assert np.array_equal(a["eta"], simulate(tuned, operating_point(tuned), disturbance(FAULT, tuned.drive))["eta"])
    assert not np.array_equal(a["eta"], b["eta"])


@pytest.mark.parametrize("name", ["pi-ff", "pi-tuned", "pi-tuned-ff", "rpb-robust"])
def test_eta0_scale_perturbs_the_operating_point_a_runner_starts_from(cfg, name):
    """The runners that start from their own cascade's operating point (eta0 gives way) apply ``eta0_scale``
    to it, so that a perturbation check reaches them."""
    run = registry.runner(name)
    scale = 1.0 + 1e-9 * np.where(np.arange(10) % 2, 1.0, -1.0)
    a, b = run(cfg, FAULT, None), run(cfg, FAULT, None, eta0_scale=scale)
    assert np.array_equal(b["eta"][0], a["eta"][0] * scale) and not np.array_equal(b["eta"][0], a["eta"][0])
    change = np.abs(b["eta"] - a["eta"]).max(axis=0)  # a rounding-sized start moves the run a little
    assert np.all(change <= 1e-6 * np.abs(a["eta"]).max(axis=0) + 1e-6) and change.max() > 0


def test_registered_on_every_family():
    for name in ("pi-tuned", "pi-ff", "pi-tuned-ff"):
        c = registry.get(name)
        assert not c.costly and c.kind == "cascade"
    assert registry.availability()["pi-tuned"] == "ok"


def _records(metrics: dict[str, tuple[float, float]], scenario: str = "test") -> list[dict]:
    return [{"controller": c, "scenario": scenario, "metrics": {"cost": j, "v_dc_min": v}}
            for c, (j, v) in metrics.items()]


def test_gap_closed_and_its_claim():
    recs = _records({"base": (1.0, 4700.0), "ocp": (0.0, 5000.0), "rpb": (0.2, 4850.0), "pi-tuned": (0.5, 4760.0)})
    g = gap_closed(recs)
    assert g["scenario"] == "test"
    assert g["cost"] == pytest.approx({"pi-tuned": 0.5, "rpb": 0.8})
    assert g["v_dc_min"] == pytest.approx({"pi-tuned": 0.2, "rpb": 0.5})
    claim, = [c for c in CLAIMS if "closes less of the gap" in c.claim]
    ev = Evidence(Config(), FAULT, recs, gap=g)
    assert claim.holds(ev) and "pi-tuned 50.0 %" in claim.measured(ev)
    better = _records({"base": (1.0, 4700.0), "ocp": (0.0, 5000.0), "rpb": (0.2, 4850.0),
                       "pi-tuned": (0.1, 4900.0)})
    assert not claim.holds(Evidence(Config(), FAULT, better, gap=gap_closed(better)))
    # without a bound on the test profile, the first fault is used; with neither, not measured
    first = _records({"base": (1.0, 4700.0), "ocp": (0.0, 5000.0), "rpb": (0.2, 4850.0)}, "test_first")
    assert gap_closed(recs[:1] + first)["scenario"] == "test_first"
    assert gap_closed(recs[:1]) is None
    assert check(Evidence(Config(), FAULT, recs[:1]), (claim,))[0].verdict == "not measured"
    no_gap = _records({"base": (0.0, 5000.0), "ocp": (0.0, 5000.0), "rpb": (0.0, 5000.0)})
    assert math.isnan(gap_closed(no_gap)["cost"]["rpb"])
