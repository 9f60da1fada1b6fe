"""The tolerant fault window (rpb.window = 'tolerant'): shut on a healthy grid, open on a fault, the offset gated."""

import dataclasses

import numpy as np
import pytest
import torch

from compare.run import controllers as registry
from compare.run.metrics import scenario_metrics
from compare.report.never_worse import plug_ins
from compare.run.scenarios import family
from ocp.model.params import Config, ConfigError, RenParams
from ocp.model.scenarios import Profile, disturbance, phase_drop
from ocp.model.steady_state import initial_state
from rpb.checkpoint import load_controller
from rpb.export import run_rpb
from rpb.imc import RpbModel, make_batch, make_step, rollout, sequence_estimate, window

TOLERANT = Config(rpb=RenParams(window="tolerant"))


def _plant_voltage(cfg, sc):
    plant = sc.plant_cfg(cfg) or cfg
    return disturbance(sc.profile, plant.drive)[:, 1:]


def test_sequence_estimate_of_a_single_phase_fault(cfg):
    """Phase C at depth Delta: positive sequence 1 - Delta/3, negative Delta/3 (per unit), exact a quarter
    period after the onset; a balanced grid is all positive sequence from the first step."""
    v = disturbance(phase_drop(1200, 300, 900, 0.6), cfg.drive)[:, 1:]
    pos, neg = sequence_estimate(v, cfg)
    np.testing.assert_allclose(pos[:300], 1.0, atol=1e-12)
    np.testing.assert_allclose(neg[:300], 0.0, atol=1e-12)
    np.testing.assert_allclose(pos[320:900], 0.8, atol=1e-12)
    np.testing.assert_allclose(neg[320:900], 0.2, atol=1e-12)


def test_tolerant_window_stays_shut_on_every_healthy_scenario():
    for sc in family(TOLERANT, "healthy"):
        assert np.all(window(_plant_voltage(TOLERANT, sc), TOLERANT) == 0), sc.name
    # the paper's window opens wherever |v_g| departs from V_g: off-nominal voltage and harmonics
    opened = {sc.name for sc in family(TOLERANT, "healthy") if window(_plant_voltage(TOLERANT, sc), Config()).any()}
    assert opened == {"healthy_v0.90", "healthy_v0.95", "healthy_v1.05", "healthy_v1.10", "healthy_h5h7",
                      "healthy_combined"}


@pytest.mark.parametrize("kind, depth", [("phase_c", 1.0), ("phase_a", 0.4), ("two_phase", 0.3),
                                         ("symmetric", 0.2)])
def test_tolerant_window_opens_at_the_onset_and_holds_after_the_clearance(kind, depth):
    r = TOLERANT.rpb
    v = disturbance(phase_drop(2400, 300, 1500, depth, kind), TOLERANT.drive)[:, 1:]
    sig = window(v, TOLERANT)
    on = np.flatnonzero(sig)
    quarter = TOLERANT.drive.steps_per_period // 4
    # one window from the onset (within a quarter period: a phase whose voltage is near 0 at the onset
    # changes the sequences slowly), no chatter
    assert 300 <= on[0] <= 300 + quarter and np.all(np.diff(on) == 1), on[:5]
    # the sequence estimate straddles the clearance for a quarter period, its change over a quarter period
    # for two; then the hold runs
    assert 1500 + r.window_hold <= on[-1] + 1 <= 1500 + 2 * quarter + r.window_hold
    assert np.array_equal(window(v[:1000], TOLERANT), sig[:1000])  # causal


def test_shallow_faults_that_the_cascade_rides_through_keep_it_shut():
    v = disturbance(phase_drop(2000, 300, 1500, 0.15), TOLERANT.drive)[:, 1:]  # negative sequence 0.05
    assert not window(v, TOLERANT).any()


def test_window_settings_are_validated():
    with pytest.raises(ConfigError, match=r"rpb.window = 'loose' is invalid"):
        RenParams(window="loose")
    with pytest.raises(ConfigError, match=r"rpb.window_band = 1.5 is invalid: must be < 1"):
        RenParams(window_band=1.5)
    with pytest.raises(ConfigError, match=r"rpb.window_hold = 0 is invalid"):
        RenParams(window_hold=0)


def _active(window_kind):
    """An untrained controller with large weights (it acts strongly), dq inputs."""
    return Config(rpb=RenParams(n_states=6, n_neurons=5, init_std=0.5, inputs="dq", window=window_kind))


def test_paper_window_leaks_the_model_mismatch_into_u_and_the_tolerant_gate_does_not(eta0):
    """Why the paper rPB acts while its window is shut: the REN always sees ``p_hat = eta - hat``, which a
    plant off the model (here R 50 % high) keeps nonzero; only its measured inputs are gated."""
    prof = Profile(600)
    sc_plant = Config().replace(drive=dataclasses.replace(Config().drive, R=1.5 * Config().drive.R))
    out = {}
    for kind in ("paper", "tolerant"):
        cfg = _active(kind)
        res = run_rpb(cfg, prof, eta0, plant_cfg=sc_plant, model=RpbModel(cfg, seed=0))
        assert np.all(res["sigma"] == 0)
        out[kind] = np.abs(res["u"]).max()
    assert out["paper"] > 1e-6 and out["tolerant"] == 0.0


def test_torch_step_gates_u_and_its_gradient():
    cfg = _active("tolerant")
    model = RpbModel(cfg, seed=0)
    profs = [Profile(160, harmonics=((5, 0.03), (7, 0.02))), phase_drop(160, 40, 120, 1.0, load=0.5)]
    batch = make_batch(cfg, profs)
    r = rollout(model, batch, make_step(cfg), keep=True)
    shut = batch.sigma[:, 0, :] == 0  # (T, B)
    assert torch.all(r.u[shut] == 0) and torch.all(r.u[:, 0] == 0)  # the healthy sample: 0 at every step
    assert r.u[:, 1][~shut[:, 1]].abs().max() > 1e-2  # it acts in the fault window
    model.zero_grad()
    rollout(model, make_batch(cfg, profs[:1]), make_step(cfg)).loss.backward()
    assert all(p.grad is None or torch.all(p.grad == 0) for p in model.parameters())


def _tolerant_plug_ins():
    out = []
    for name in plug_ins():
        c = registry.get(name)
        _, own = load_controller(registry.ROOT / c.needs[0], Config())
        if own.rpb.window == "tolerant":
            out.append(name)
    return out


@pytest.mark.slow
def test_every_tolerant_plug_in_is_its_cascade_on_the_healthy_family():
    """Offset 0 at every step (below 1e-12) and the metrics of the cascade it plugs into (to 1e-9), on every
    scenario of the healthy family (grid voltage and frequency off nominal, harmonics, R and L off)."""
    names = _tolerant_plug_ins()
    assert "rpb-robust" in names
    cfg = Config()
    for name in names:
        cascade = registry.get(name).plugs_into or registry.reference().name
        for sc in family(cfg, "healthy"):
            plant = sc.plant_cfg(cfg)
            eta0 = initial_state(plant or cfg, sc.profile)
            base = registry.run_base(cfg, sc.profile, eta0, plant_cfg=plant)
            mine = registry.runner(name)(cfg, sc.profile, eta0, plant_cfg=plant)
            theirs = registry.runner(cascade)(cfg, sc.profile, eta0, plant_cfg=plant)
            assert np.abs(mine["u"]).max() < 1e-12, (name, sc.name)
            a = scenario_metrics(mine, plant or cfg, sc.fault, base, sc.settled_after)
            b = scenario_metrics(theirs, plant or cfg, sc.fault, base, sc.settled_after)
            for k, va in a.items():
                if k.startswith("step_time"):  # the controller's computing time, not the drive's behaviour
                    continue
                if b[k] is None or va is None:  # a metric that does not apply (both)
                    assert va is None and b[k] is None, (name, sc.name, k)
                    continue
                assert va == pytest.approx(b[k], rel=1e-9, abs=1e-9), (name, sc.name, k)
