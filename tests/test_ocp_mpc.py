"""NMPC (ocp.mpc): the runner contract of afe simulate, timing, and that the oracle helps."""

import numpy as np
import pytest

from compare.controllers import runner as get_runner
from ocp.closed_loop import simulate
from ocp.metrics import trajectory_metrics
from ocp.params import Config, MpcParams
from ocp.scenarios import balanced, disturbance, phase_drop

STEPS = 160


@pytest.fixture(scope="module")
def mpc_cfg():
    return Config(mpc=MpcParams(horizon=10, max_iter=20))


@pytest.mark.parametrize("name", ["mpc", "mpc-oracle"])
def test_runner_contract(name, mpc_cfg, eta0):
    traj = get_runner(name)(mpc_cfg, phase_drop(STEPS, 20, 120, 1.0), eta0)
    assert traj["eta"].shape == (STEPS + 1, 10) and traj["u"].shape == (STEPS, 2)
    assert traj["signals"].shape[0] == STEPS and traj["step_time"].shape == (STEPS,)
    assert np.all(traj["step_time"] > 0) and np.all(np.isfinite(traj["eta"]))


@pytest.mark.parametrize("name", ["mpc", "mpc-oracle"])
def test_no_fault_mpc_is_the_base(name, mpc_cfg, eta0):
    prof = balanced(40)
    traj = get_runner(name)(mpc_cfg, prof, eta0)
    base = simulate(mpc_cfg, eta0, disturbance(prof, mpc_cfg.drive))
    # the u regularisation keeps u at zero along the flat directions of the loss; the causal
    # prediction (measured phasor rotating at 50 Hz) is exact without a fault
    assert np.abs(traj["u"]).max() < 1e-4
    assert np.abs(traj["eta"][:, 1] - base["eta"][:, 1]).max() < 1e-2  # volts


def test_oracle_beats_base(mpc_cfg, eta0):
    prof = phase_drop(STEPS, 20, 120, 1.0)
    base = trajectory_metrics(simulate(mpc_cfg, eta0, disturbance(prof, mpc_cfg.drive)), mpc_cfg)
    oracle = trajectory_metrics(get_runner("mpc-oracle")(mpc_cfg, prof, eta0), mpc_cfg)
    assert oracle["cost"] < 0.1 * base["cost"]
    assert oracle["v_dc_min"] > base["v_dc_min"]
