"""The causal grid-voltage predictor: exact on a fault of constant shape, on a distorted grid and a grid off
its frequency, better than the held vector, onsets."""

import dataclasses

import casadi as ca
import numpy as np
import pytest

from ocp.control.grid_predictor import (SequenceEstimator, held_sequences, n_sequences, predict, predicted_step,
                                        prediction_errors, sequence_estimates)
from ocp.model.params import ConfigError, PredictorParams
from ocp.model.scenarios import Fault, Profile, disturbance, phase_drop

N = 40


@pytest.mark.parametrize("kind, depth", [("phase_c", 1.0), ("two_phase", 0.6), ("phase_a", 0.3), ("symmetric", 0.5)])
def test_exact_on_a_constant_unbalanced_fault_after_a_quarter_period(cfg, kind, depth):
    start, end = 300, 700
    d = disturbance(phase_drop(900, start, end, depth, kind), cfg.drive)
    q = cfg.drive.steps_per_period // 4
    est = sequence_estimates(d, cfg)
    for t in range(start + q, end - N):
        assert np.abs(predict(est[t], N, cfg) - d[t:t + N]).max() <= 1e-9
    if kind != "symmetric":  # an unbalanced fault has a negative sequence: the held vector misses it
        assert np.hypot(est[start + q, 3], est[start + q, 4]) > 0.1 * cfg.drive.V_g * depth


def test_its_error_is_below_the_held_vectors(cfg):
    """Over the horizons that touch a fault (a horizon that reaches past a clearance nobody can foresee may
    favour either prediction): the mean error far below the held vector's; both exact on a balanced grid."""
    prof = Profile(1600, (Fault(300, 800, 0.7, "phase_b"), Fault(1000, 1300, 0.4, "two_phase")))
    e = prediction_errors(disturbance(prof, cfg.drive), N, cfg)
    touch = np.convolve(prof.fault_mask(), np.ones(N), "full")[N - 1:N - 1 + e["held"].size] > 0
    assert e["sequences"][touch].mean() < 0.25 * e["held"][touch].mean()  # incl. the unknowable pre-onset steps
    assert e["held"][~touch].max() <= 1e-9 and e["sequences"][~touch].max() <= 1e-9  # a balanced grid: both exact


def test_onset_and_clearance(cfg):
    """The event step predicts the held vector, the next ones fit the samples since the event (exact here);
    a clearance back to the balanced grid is exact from its first step."""
    start, end = 300, 500
    d = disturbance(phase_drop(700, start, end, 1.0), cfg.drive)
    est = SequenceEstimator(cfg)
    out = []
    for t, row in enumerate(d):
        out.append(est.update(row))
        if t == start:
            assert est.since_event == 1
            assert np.allclose(out[-1], held_sequences(row, cfg), rtol=0.0, atol=1e-9)
        if t == start + 1:
            assert est.since_event == 2
    out = np.array(out)
    for t in list(range(start + 1, start + 25)) + list(range(end, end + 25)):
        assert np.abs(predict(out[t], N, cfg) - d[t:t + N]).max() <= 1e-7
    # the fit after an onset is closer than the held vector over the whole quarter period
    e = prediction_errors(d, N, cfg)
    q = cfg.drive.steps_per_period // 4
    assert e["sequences"][start:start + q].mean() < 0.1 * e["held"][start:start + q].mean()


@pytest.mark.parametrize("kind, depth", [("phase_c", 1.0), ("two_phase", 0.6), ("symmetric", 0.5)])
def test_exact_on_a_distorted_grid_and_through_a_fault_that_scales_its_harmonics(cfg, kind, depth):
    """3 % of 5th and 2 % of 7th harmonic (the fault scales them with its phases): exact a half period after
    the start and after the onset, one event per onset and clearance (the carried harmonics, off inside the
    fault, do not restart the fit), and on an unbalanced fault the held vector far off."""
    start, end, w = 300, 700, cfg.drive.steps_per_period // 2
    d = disturbance(Profile(900, (Fault(start, end, depth, kind),), harmonics=((5, 0.03), (7, 0.02))), cfg.drive)
    est = SequenceEstimator(cfg)
    out, events = [], []
    for t, row in enumerate(d):
        out.append(est.update(row))
        if est.since_event == 1:
            events.append(t)
    assert events == [0, start, end]
    for t in [*range(w, start - N), *range(start + w, end - N), *range(end + w, 900 - N)]:
        assert np.abs(predict(out[t], N, cfg) - d[t:t + N]).max() <= 1e-8
    if kind != "symmetric":  # there the held vector misses only the scaled harmonics
        e = prediction_errors(d, N, cfg)
        assert e["sequences"][w:].mean() < 0.2 * e["held"][w:].mean()


def test_a_grid_off_its_frequency_is_predicted_by_the_drift_term(cfg):
    """0.5 % fast: the held vector (nominal rotation) is off by the growing phase error; the fit's drift term
    takes it to a second-order error."""
    fast = dataclasses.replace(cfg.drive, f_grid=1.005 * cfg.drive.f_grid)
    d = disturbance(Profile(600), fast)
    e = prediction_errors(d, N, cfg)
    w = cfg.drive.steps_per_period // 2
    assert e["held"][w:].min() > 10.0
    assert e["sequences"][w:].max() < 0.05 * e["held"][w:].min()


def test_without_harmonics_the_estimate_is_the_fundamentals(cfg):
    plain = cfg.replace(predictor=PredictorParams(harmonics=""))
    assert n_sequences(plain) == 7 and n_sequences(cfg) == 15
    d = disturbance(phase_drop(700, 300, 500, 0.8, "two_phase"), cfg.drive)
    a, b = sequence_estimates(d, plain), sequence_estimates(d, cfg)
    # no distortion: the harmonics' sequences are zero and the fundamental's the same
    assert np.abs(b[:, 5:13]).max() < 1e-8
    assert np.allclose(a[:, :5], b[:, :5], rtol=0.0, atol=1e-8)


def test_one_formula_for_numpy_and_casadi(cfg):
    s = np.random.default_rng(0).normal(scale=1e3, size=n_sequences(cfg))
    sym = ca.MX.sym("s", s.size)
    f = ca.Function("p", [sym], [ca.vertcat(*predicted_step(sym, 7, cfg))])
    assert np.allclose(np.asarray(f(s)).ravel(), predict(s, 8, cfg)[7], rtol=0.0, atol=1e-9)


def test_bad_settings_are_refused(cfg):
    with pytest.raises(ConfigError, match="predictor.min_fit = 1"):
        PredictorParams(min_fit=1)
    with pytest.raises(ConfigError, match="predictor.harmonics = '5,x' is invalid: must be comma-separated"):
        PredictorParams(harmonics="5,x")
    with pytest.raises(ConfigError, match="orders must be distinct integers >= 2 \\(got 1\\)"):
        PredictorParams(harmonics="1,5")
    with pytest.raises(ConfigError, match="got 7"):
        PredictorParams(harmonics="7,5,7")
    with pytest.raises(ConfigError, match="not distinguishable"):  # order 79 of 80 steps per period aliases -1
        SequenceEstimator(cfg.replace(predictor=PredictorParams(harmonics="79")))
    with pytest.raises(ValueError, match="horizon n = 50"):
        prediction_errors(np.zeros((30, 3)), 50, cfg)


def test_the_report_table_puts_the_predictor_below_the_held_vector(cfg):
    """The report's table (from the scenarios' disturbances alone): on an unbalanced family the sequences'
    error is far below the held vector's, inside the fault exact; on the symmetric family both are exact there;
    on a healthy grid off its frequency or distorted (the plant's grid) far below the held vector's."""
    from compare.report.document import _prediction_table
    from compare.run.scenarios import family

    recs = [{"scenario": sc.name, "family": fam} for fam in ("two_phase", "symmetric") for sc in family(cfg, fam)[:2]]
    recs += [{"scenario": name, "family": "healthy"} for name in ("healthy_f1.005", "healthy_h5h7")]
    rows = {line.split("|")[1].strip(): [float(x) for x in line.split("|")[3:7]] + line.split("|")[7:9]
            for line in _prediction_table(recs, cfg).splitlines()[2:]}
    held, _, seq, _, held_in, seq_in = rows["two_phase"]
    assert seq < 0.1 * held and float(held_in) > 100.0 and float(seq_in) < 1e-9
    assert float(rows["symmetric"][4]) < 1e-9 and float(rows["symmetric"][5]) < 1e-9
    held, held_worst, seq, seq_worst = rows["healthy"][:4]
    assert held > 5.0 and seq < 0.1 * held and seq_worst < 0.1 * held_worst
