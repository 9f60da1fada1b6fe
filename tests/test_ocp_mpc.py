"""NMPC (ocp.control.mpc): causal and oracle under a phase loss, nominal operation, timing."""

import numpy as np
import pytest

from compare.run.controllers import runner as get_runner
from ocp.model.closed_loop import simulate
from ocp.model.metrics import trajectory_metrics
from ocp.model.params import Config, MpcParams
from ocp.model.scenarios import balanced, disturbance, phase_drop

STEPS = 160


@pytest.fixture(scope="module")
def mpc_cfg():
    return Config(mpc=MpcParams(horizon=10, max_iter=20))


@pytest.fixture(scope="module")
def phase_loss(mpc_cfg, eta0):
    """A full phase loss on steps [20, 120): the base controller, the causal and the oracle NMPC."""
    prof = phase_drop(STEPS, 20, 120, 1.0)
    return {"base": simulate(mpc_cfg, eta0, disturbance(prof, mpc_cfg.drive)),
            **{name: get_runner(name)(mpc_cfg, prof, eta0) for name in ("mpc", "mpc-oracle")}}


def test_causal_mpc_under_a_fault(mpc_cfg, phase_loss):
    """The causal NMPC cannot see the fault coming, then keeps v_dc inside the band through it."""
    causal, oracle = phase_loss["mpc"], phase_loss["mpc-oracle"]
    # before the onset only the oracle, which is told the future grid voltage, acts
    assert np.abs(causal["u"][:20]).max() < 1e-3 < np.abs(oracle["u"][:20]).max()
    m = trajectory_metrics(causal, mpc_cfg)
    base = trajectory_metrics(phase_loss["base"], mpc_cfg)
    assert base["v_dc_min"] < mpc_cfg.drive.v_min < m["v_dc_min"]
    assert m["cost"] < 1e-3 * base["cost"]
    assert causal["solver_success"].mean() > 0.9


@pytest.mark.parametrize("name", ["mpc", "mpc-oracle"])
def test_no_fault_mpc_is_the_base(name, mpc_cfg, eta0):
    prof = balanced(40)
    traj = get_runner(name)(mpc_cfg, prof, eta0)
    base = simulate(mpc_cfg, eta0, disturbance(prof, mpc_cfg.drive))
    # the u regularisation keeps u at zero along the flat directions of the loss; the causal
    # prediction (measured phasor rotating at 50 Hz) is exact without a fault
    assert np.abs(traj["u"]).max() < 1e-4
    assert np.abs(traj["eta"][:, 1] - base["eta"][:, 1]).max() < 1e-2  # volts


def test_the_causal_mpc_comes_near_the_oracle_and_beats_the_base(mpc_cfg, phase_loss):
    base, causal, oracle = (trajectory_metrics(phase_loss[k], mpc_cfg) for k in ("base", "mpc", "mpc-oracle"))
    # the causal prediction (ocp.control.grid_predictor) knows the unbalanced grid from the second step of the fault
    # on: the causal NMPC is within a few times the oracle's cost, both far below the base's
    assert max(oracle["cost"], causal["cost"]) < 1e-3 * base["cost"]
    assert causal["cost"] < 10.0 * oracle["cost"]
    assert min(oracle["v_dc_min"], causal["v_dc_min"]) > base["v_dc_min"] + 100.0
    assert abs(causal["v_dc_min"] - oracle["v_dc_min"]) < 5.0
