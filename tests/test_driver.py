"""The one closed-loop driver: what a controller sees, bit-for-bit plant stepping, timing, divergence."""

from __future__ import annotations

import numpy as np
import pytest

from compare.run import controllers as registry
from ocp.control import driver
from ocp.control.cascades import Cascade
from ocp.control.protocol import Controller, SplitController
from ocp.model.closed_loop import DivergedError, simulate
from ocp.model.scenarios import disturbance, phase_drop

FAULT = phase_drop(300, 50, 250, 1.0)


class Spy:
    """Records what it is handed; ``u`` a fixed small offset (or NaN from ``bad_at``)."""

    cascade = None
    in_c = False

    def __init__(self, bad_at: int | None = None):
        self.bad_at, self.seen = bad_at, []

    def reset(self, eta0, profile, plant):
        self.seen = [("reset", np.array(eta0))]

    def step(self, eta, d):
        self.seen.append((np.array(eta), np.array(d)))
        return np.full(2, np.nan) if len(self.seen) - 2 == self.bad_at else np.array([0.01, -0.01])

    def record(self):
        return {"calls": np.array(len(self.seen) - 1)}


class Split(Spy):
    def feedback(self, eta, d):
        return self.step(eta, d)

    def prepare(self):
        pass


def test_a_controller_sees_each_measurement_in_turn_and_the_plant_steps_with_its_u(cfg, eta0):
    spy = Spy()
    assert isinstance(spy, Controller) and not isinstance(spy, SplitController)
    tr = driver.run(spy, cfg, FAULT, eta0)
    d = disturbance(FAULT, cfg.drive)
    assert np.array_equal(spy.seen[0][1], eta0) and int(tr["calls"]) == FAULT.steps
    for t, (eta, d_t) in enumerate(spy.seen[1:]):
        assert np.array_equal(eta, tr["eta"][t]) and np.array_equal(d_t, d[t])
    ref = simulate(cfg, eta0, d, np.tile([0.01, -0.01], (FAULT.steps, 1)))
    assert np.array_equal(tr["eta"], ref["eta"]) and np.array_equal(tr["signals"], ref["signals"])
    assert tr["step_time"].shape == (FAULT.steps,) and np.all(tr["step_time"] > 0)
    assert "step_time_feedback" not in tr and "step_time_c" not in tr


def test_the_reference_through_the_driver_is_the_fast_simulation_bit_for_bit(cfg, eta0):
    """What the suite takes residuals against (:func:`compare.run.controllers.run_base`, ``simulate``) is the
    driver's run of the reference controller."""
    tr = registry.runner(registry.reference().name)(cfg, FAULT, eta0)
    ref = registry.run_base(cfg, FAULT, eta0)
    assert np.array_equal(tr["eta"], ref["eta"]) and np.array_equal(tr["u"], np.zeros((FAULT.steps, 2)))
    assert isinstance(Cascade(cfg), Controller)


def test_a_split_controller_gets_its_feedback_latency_timed_apart(cfg, eta0):
    split = Split()
    assert isinstance(split, SplitController)
    tr = driver.run(split, cfg, FAULT, eta0)
    fb = tr["step_time_feedback"]
    assert fb.shape == (FAULT.steps,) and np.all(fb > 0) and np.all(fb <= tr["step_time"])


def test_a_non_finite_offset_stops_the_run_and_is_named(cfg, eta0):
    spy = Spy(bad_at=120)
    with pytest.raises(DivergedError, match="offset u .* not finite from step 120"):
        driver.run(spy, cfg, FAULT, eta0)
    assert len(spy.seen) - 1 == 121  # the loop stops at the first non-finite state
