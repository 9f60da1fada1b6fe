"""A model-mismatch run: the controllers act on the mismatched plant and predict with the nominal model."""

from __future__ import annotations

import numpy as np
import pytest

from compare.run.controllers import runner
from compare.run.scenarios import family
from ocp.model.closed_loop import simulate
from ocp.model.metrics import trajectory_metrics
from ocp.model.scenarios import disturbance
from ocp.model.steady_state import operating_point


@pytest.fixture(scope="module")
def mismatch(cfg):
    """The suite's L +20 % scenario: the plant, its own operating point, base and rPB on it."""
    (sc,) = [s for s in family(cfg, "mismatch") if s.name == "mismatch_L+20"]
    plant = sc.plant_cfg(cfg)
    eta0 = operating_point(plant)
    runs = {name: runner(name)(cfg, sc.profile, eta0, plant_cfg=plant) for name in ("base", "rpb")}
    return sc, plant, eta0, runs


def test_the_base_controller_runs_on_the_mismatched_plant(cfg, mismatch):
    sc, plant, eta0, runs = mismatch
    assert plant.drive.L == pytest.approx(1.2 * cfg.drive.L) and plant.controller == cfg.controller
    # the base controller has no model: the plant alone decides, bit for bit
    exact = simulate(plant, eta0, disturbance(sc.profile, plant.drive))
    np.testing.assert_array_equal(runs["base"]["eta"], exact["eta"])
    nominal = simulate(cfg, eta0, disturbance(sc.profile, cfg.drive))
    assert np.abs(nominal["eta"][:, 2:4] - exact["eta"][:, 2:4]).max() > 1.0  # amperes: L matters


def test_rpb_predicts_with_the_nominal_model_and_still_helps(cfg, mismatch):
    sc, plant, eta0, runs = mismatch
    rpb, start = runs["rpb"], sc.fault[0]
    # with a matched model rPB is exactly inactive before the fault; here its internal model (the
    # nominal L) mispredicts the plant from the first step, the residual is not zero and rPB acts
    assert np.abs(rpb["u"][:start]).max() > 1e-6
    matched = runner("rpb")(cfg, sc.profile, operating_point(cfg))
    assert np.abs(matched["u"][:start]).max() == 0.0
    m, b = trajectory_metrics(rpb, plant), trajectory_metrics(runs["base"], plant)
    assert m["v_dc_min"] > b["v_dc_min"] + 50.0 and m["cost"] < 0.1 * b["cost"]
