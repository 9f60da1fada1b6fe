"""The IMC loop: window, zero action in nominal operation, decay after a fault (torch and CasADi)."""

import dataclasses

import numpy as np
import pytest
import torch

from compare.run.controllers import run_base
from ocp.model.backends import NUMPY
from ocp.model.closed_loop import STATES, simulate, step
from ocp.model.params import Config, ConfigError, RenParams
from ocp.model.per_unit import E_F, state_scale
from ocp.model.scenarios import Profile, balanced, disturbance, fault_set, phase_drop
from ocp.model.scenarios import test_profile as paper_profile
from ocp.model.steady_state import initial_state, operating_point
from rpb.export import run_rpb
from rpb.imc import (MLP_INPUTS, REN_MEASURED, RpbModel, base_reference, input_scale, make_batch, make_step, rollout,
                     window)


@pytest.fixture(scope="module")
def active_cfg():
    """Large initial weights, so that an untrained controller acts strongly."""
    return Config(rpb=RenParams(n_states=6, n_neurons=5, init_std=0.5))


def test_window_opens_with_the_fault_and_closes_at_a_zero_crossing(cfg):
    prof = phase_drop(2000, 300, 1517, 0.5)
    v = disturbance(prof, cfg.drive)[:, 1:]
    sig = window(v, cfg)
    on = np.flatnonzero(sig)
    assert on[0] == 300 and np.all(np.diff(on) == 1)  # one contiguous window, from the onset
    end = on[-1] + 1
    assert 1517 <= end <= 1517 + cfg.rpb.hold_max
    assert np.sign(v[end, 1]) != np.sign(v[end - 1, 1])  # it closes at a zero crossing of v_beta
    assert np.all(window(disturbance(balanced(500), cfg.drive)[:, 1:], cfg) == 0)
    assert np.array_equal(window(v[:1000], cfg), sig[:1000])  # causal


def test_window_is_held_at_most_hold_max(cfg):
    c = cfg.replace(rpb=RenParams(hold_max=5))
    prof = phase_drop(600, 100, 301, 0.5)
    sig = window(disturbance(prof, c.drive)[:, 1:], c)
    assert np.flatnonzero(sig)[-1] <= 300 + 5


@pytest.mark.parametrize("inputs, load", [("alphabeta", None), ("dq", 0.4)])
def test_nominal_operation_rpb_is_exactly_inactive(active_cfg, inputs, load):
    cfg = active_cfg.replace(rpb=dataclasses.replace(active_cfg.rpb, inputs=inputs))
    model = RpbModel(cfg, seed=0)
    prof = Profile(400, load=load)
    eta0 = initial_state(cfg, prof)
    batch = make_batch(cfg, [prof])
    with torch.no_grad():
        r = rollout(model, batch, make_step(cfg), keep=True)
    assert torch.all(r.u == 0)
    res = run_rpb(cfg, prof, eta0, model=model)
    base = run_base(cfg, prof, eta0)
    assert np.all(res["u"] == 0) and np.all(res["sigma"] == 0)
    np.testing.assert_array_equal(res["eta"], base["eta"])  # tracks exactly like the base controller
    np.testing.assert_array_equal(r.eta[:, 0].numpy(), base["eta"])  # the torch path too


def test_after_a_fault_u_decays_and_the_trajectory_rejoins_the_base(cfg, eta0):
    """The shipped controller after a Delta = 1 fault.

    Measured: 100 ms (400 steps) after the window closes, |u| < 1e-70 and the
    gap to the base controller's trajectory is 0.49 % of v_ref in v_dc and
    0.02 % of i_max in i_g; it then shrinks at the base cascade's own rate
    (0.08 % in v_dc after 800 ms, 0.012 % after 1.5 s). The speed is identical.
    """
    prof = phase_drop(8000, 300, 1517, 1.0)
    res = run_rpb(cfg, prof, eta0)
    base = run_base(cfg, prof, eta0)
    close = int(np.flatnonzero(res["sigma"])[-1]) + 1
    assert np.abs(res["u"][:1517]).max() > 1e-2  # it did act during the fault

    def gap(t):
        v = np.abs(res["eta"][t:, 1] - base["eta"][t:, 1]).max() / cfg.drive.v_ref
        i = np.abs(res["eta"][t:, 2:4] - base["eta"][t:, 2:4]).max() / cfg.drive.i_max
        return v, i

    t100 = close + 400
    assert np.abs(res["u"][t100:]).max() < 1e-12
    v100, i100 = gap(t100)
    assert v100 < 1e-2 and i100 < 1e-3, (v100, i100)
    v_late, i_late = gap(close + 6000)
    assert v_late < 0.05 * v100 and i_late < 0.05 * i100  # converging to the base trajectory
    np.testing.assert_array_equal(res["eta"][:, 0], base["eta"][:, 0])  # rPB does not touch the shaft


def test_the_inputs_rpb_sees_are_per_unit(cfg, eta0):
    """Each measured input, scaled by its base, spans O(1) over the test profile's faults (base controller).

    Peaks of 0.94 to 1.02 here; a base taken for another signal (i_max for V_g, V_g for v_ref, ...)
    is off by at least 1.4 times.
    """
    traj = run_base(cfg, paper_profile(cfg), eta0)
    eta, d = traj["eta"][:-1], traj["d"]
    signal = {"v_dc": eta[:, 1], "i_a": eta[:, 2], "i_b": eta[:, 3], "v_a": d[:, 1], "v_b": d[:, 2],
              "tau_l": d[:, 0]}
    for names in (REN_MEASURED, MLP_INPUTS):
        peak = np.array([np.abs(signal[k]).max() for k in names]) * input_scale(cfg, names)
        assert np.all((0.9 < peak) & (peak < 1.1)), dict(zip(names, peak))


@pytest.mark.slow
def test_compiled_step_gives_the_eager_loss_and_gradients():
    """``make_step(compile=True)``, the training path, against the eager step: float32 rounding apart.

    A short horizon (16 steps, 4 calls of ``train.unroll`` = 4 steps) with a fault from step 2, so that
    the REN sees a residual and every parameter gets a gradient.
    """
    cfg = Config.from_dict({"scenarios": {"n_train": 3, "fault_start": 2, "fault_length": 8, "fault_jitter": 4,
                                          "horizon": 16}})
    dtype, unroll = torch.float32, cfg.train.unroll
    model = RpbModel(cfg, seed=0).to(dtype)
    batch = make_batch(cfg, fault_set(cfg, "train"), operating_point(cfg)).to(dtype)
    out = {}
    for compiled in (False, True):
        model.zero_grad()
        res = rollout(model, batch, make_step(cfg, compile=compiled, dtype=dtype, unroll=unroll), unroll)
        res.loss.backward()
        out[compiled] = (res.loss.detach(), [p.grad.clone() for p in model.parameters()])
    (l0, g0), (l1, g1) = out[False], out[True]
    assert torch.isclose(l1, l0, rtol=1e-5, atol=0.0)
    assert all(g.abs().max() > 0 for g in g0)  # every parameter takes part
    for a, b in zip(g0, g1):
        assert torch.allclose(b, a, rtol=1e-4, atol=1e-5 * float(a.abs().max()))


def test_the_residual_of_e_f_is_exactly_zero(cfg):
    """``state_base`` may put ``e_f`` on any base: its update reads v_dc and e_f only, never d.

    So plant and internal model, fed the same state and u under different grid voltages, agree on
    it bit for bit, and rPB's input for it is 0 at every step.
    """
    rng = np.random.default_rng(0)
    eta = [rng.uniform(0.5, 1.5, 50) * b for b in state_scale(cfg)]
    u = [rng.normal(0, 0.2, 50), rng.normal(0, 0.2, 50)]
    d, d_other = ([np.full(50, cfg.drive.tau_l), rng.normal(0, 3000, 50), rng.normal(0, 3000, 50)]
                  for _ in range(2))
    (plant, _), (model, _) = step(eta, u, d, cfg, NUMPY), step(eta, u, d_other, cfg, NUMPY)
    np.testing.assert_array_equal(plant[E_F], model[E_F])
    assert np.abs(plant[STATES.index("i_a")] - model[STATES.index("i_a")]).min() > 0  # d does reach the rest


def test_worse_term_is_zero_for_the_base_controller_and_counts_only_the_excess(active_cfg):
    """``train.worse_weight``: relu(l_t - l_t^base); the base controller itself (u = 0) scores 0."""
    cfg = active_cfg.replace(train=dataclasses.replace(active_cfg.train, worse_weight=2.0))
    profs = [phase_drop(300, 50, 250, 1.0, "phase_b", load=0.6), phase_drop(300, 60, 200, 0.5)]
    batch = make_batch(cfg, profs)
    assert batch.reference.shape == (300, 3, 2)
    assert torch.equal(batch.reference[..., :1], torch.from_numpy(
        base_reference(cfg, profs[:1], batch.eta0[:, :1].numpy())))
    base_loss = batch.reference[:, 0]
    idle = RpbModel(cfg, seed=0)
    with torch.no_grad():
        idle.mlp.weights[-1].zero_()
        idle.mlp.biases[-1].zero_()  # M_inf = tanh(0) = 0, so u = 0: the base controller
        r0 = rollout(idle, batch, make_step(cfg))
        r1 = rollout(RpbModel(cfg, seed=0), batch, make_step(cfg))
    # zero to the rounding of the torch path against the CasADi base run (1e-11 relative)
    assert r0.loss_terms.shape == (4,) and 0.0 <= float(r0.loss_terms[3]) < 1e-10 * float(base_loss.mean())
    assert float(r0.loss_terms[:3].sum()) == pytest.approx(float(base_loss.mean()), rel=1e-9)
    assert float(r1.loss_terms[3]) > 0.0  # an untrained controller is worse somewhere


def test_never_worse_barrier_is_the_excess_over_the_cascades_extremes(active_cfg):
    """``train.never_weight``: v_dc below the cascade's lowest and |i_g| above its highest, squared per unit;
    zero for the cascade itself, and on an untrained rPB equal to the barrier recomputed from its trajectory."""
    cfg = active_cfg.replace(train=dataclasses.replace(active_cfg.train, never_weight=3.0))
    profs = [phase_drop(300, 50, 250, 1.0, "phase_a", load=0.4), phase_drop(300, 60, 200, 0.6)]
    batch = make_batch(cfg, profs)
    ref = batch.reference
    assert torch.all(ref[:, 1] == ref[0, 1]) and torch.all(ref[:, 2] == ref[0, 2])  # extremes, not stages
    idle = RpbModel(cfg, seed=0)
    with torch.no_grad():
        idle.mlp.weights[-1].zero_()
        idle.mlp.biases[-1].zero_()
        r0 = rollout(idle, batch, make_step(cfg))
        r1 = rollout(RpbModel(cfg, seed=0), batch, make_step(cfg), keep=True)
    assert 0.0 <= float(r0.loss_terms[3]) < 1e-20
    eta = r1.eta[1:].numpy()  # (T, B, 10)
    v_low, i_high = ref[0, 1].numpy(), ref[0, 2].numpy()
    below = np.maximum(v_low - eta[..., 1], 0.0) / cfg.drive.v_ref
    above = np.maximum(np.hypot(eta[..., 2], eta[..., 3]) - i_high, 0.0) / cfg.drive.i_max
    expected = 3.0 * (below ** 2 + above ** 2).mean()
    assert expected > 1e-8  # the untrained controller does leave the cascade's envelope
    assert float(r1.loss_terms[3]) == pytest.approx(expected, rel=1e-9)


def test_never_worse_against_own_and_paper_takes_the_stricter_extremes():
    """``train.never_against = 'own+paper'`` on a cascade with other gains: the floor of v_dc is the higher of
    the two cascades' minima and the ceiling of |i_g| the lower of their maxima, each cascade from its own
    operating point; with 'own' they are the own cascade's alone."""
    from ocp.control.cascades import TUNED_FF, gains_file
    from ocp.model.scenarios import disturbance
    from ocp.model.steady_state import initial_state

    own = Config(controller=gains_file(TUNED_FF))
    prof = phase_drop(400, 100, 350, 1.0, "phase_b", load=0.5)
    ref = {}
    for against in ("own", "own+paper"):
        cfg = own.replace(train=dataclasses.replace(own.train, never_weight=1.0, never_against=against))
        ref[against] = make_batch(cfg, [prof]).reference[0, 1:, 0].numpy()
    runs = {name: simulate(c, initial_state(c, prof), disturbance(prof, c.drive))["eta"][1:]
            for name, c in (("own", own), ("paper", Config()))}
    low = {k: e[:, 1].min() for k, e in runs.items()}
    high = {k: np.hypot(e[:, 2], e[:, 3]).max() for k, e in runs.items()}
    assert low["own"] != pytest.approx(low["paper"], abs=1.0)  # the two cascades do differ here
    np.testing.assert_allclose(ref["own"], [low["own"], high["own"]], rtol=1e-12)
    np.testing.assert_allclose(ref["own+paper"], [max(low.values()), min(high.values())], rtol=1e-12)


def test_reweighted_step_is_the_step_built_for_those_weights(active_cfg):
    """The loss weights are an input of the step: reweighting one step gives, bit for bit, the loss of a step
    built for the new weights; a step cannot switch the never-worse term on or off."""
    cfg = active_cfg.replace(train=dataclasses.replace(active_cfg.train, never_weight=3e4))
    other = cfg.replace(loss=dataclasses.replace(cfg.loss, alpha_v=1e5, alpha_nom=3.0),
                        train=dataclasses.replace(cfg.train, never_weight=1e5, worse_weight=2.0))
    batch = make_batch(cfg, [phase_drop(40, 8, 30, 1.0)])
    model = RpbModel(cfg, seed=0)
    with torch.no_grad():
        a = rollout(model, batch, make_step(cfg).reweighted(other)).loss_terms
        b = rollout(model, batch, make_step(other)).loss_terms
        c = rollout(model, batch, make_step(cfg)).loss_terms
    assert torch.equal(a, b) and not torch.equal(a, c)
    with pytest.raises(ConfigError, match="cannot take weights with them both 0"):
        make_step(cfg).reweighted(active_cfg)


@pytest.mark.slow
def test_a_sweep_over_barrier_weights_compiles_once():
    """Three barrier weights through one compiled step: dynamo compiles the forward graph once (a new weight is
    a new input value, not a new graph)."""
    from torch._dynamo.utils import counters

    cfg = Config.from_dict({"rpb": {"n_states": 3, "n_neurons": 3}})
    model = RpbModel(cfg, seed=0).to(torch.float32)
    batch = make_batch(cfg, [phase_drop(8, 2, 6, 1.0)]).to(torch.float32)
    step = make_step(cfg, compile=True, dtype=torch.float32, unroll=4)
    losses, graphs = [], []
    for k in (1.0, 3.0, 10.0):  # the barrier weights and, to see the change on a short run, the nominal one
        w = dataclasses.replace(cfg.loss, alpha_nom=k, alpha_v=k * 1e4, alpha_i=k * 1e3)
        res = rollout(model, batch, step.reweighted(cfg.replace(loss=w)), 4)
        res.loss.backward()
        losses.append(float(res.loss_terms[0].detach()))
        graphs.append(int(counters["stats"]["unique_graphs"]))
    assert graphs[0] >= 1 and graphs[-1] == graphs[0]
    assert losses[0] > 0 and losses[2] == pytest.approx(10 * losses[0], rel=1e-5)  # the weights did change
