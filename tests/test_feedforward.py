"""The load-power feedforward option of the cascade (``controller.K_ff``) on the three backends."""

from dataclasses import replace

import casadi as ca
import numpy as np
import pytest
import torch

from ocp.model.backends import NUMPY
from ocp.model.closed_loop import SIGNALS, closed_loop_function, signals_function, simulate, step, torch_signals
from ocp.model.params import Config, load_config
from ocp.model.scenarios import disturbance, phase_drop
from ocp.model.steady_state import operating_point

STEPS = 700  # the fault starts at 300: 400 steps of it


def _paths(cfg: Config, eta0: np.ndarray, d: np.ndarray) -> dict[str, np.ndarray]:
    """States (T+1, 10) and signals (T, n) of the CasADi, torch float64 and numpy paths."""
    out = {"casadi": simulate(cfg, eta0, d)}
    xt, xn = torch.tensor(eta0[None]), list(eta0)
    eta_t, sig_t, eta_n, sig_n = [eta0], [], [eta0], []
    for k in range(d.shape[0]):
        xt, st = torch_signals(xt, torch.zeros(1, 2, dtype=torch.float64), torch.tensor(d[k:k + 1]), cfg)
        eta_t.append(xt.numpy()[0])
        sig_t.append(st.numpy()[0])
        xn, sn = step(xn, [0.0, 0.0], list(d[k]), cfg, NUMPY)
        eta_n.append(np.array(xn))
        sig_n.append(np.array(sn))
    out["torch"] = {"eta": np.array(eta_t), "signals": np.array(sig_t)}
    out["numpy"] = {"eta": np.array(eta_n), "signals": np.array(sig_n)}
    return out


def _rel(a: np.ndarray, ref: np.ndarray) -> float:
    return float((np.abs(a - ref) / np.maximum(np.abs(ref).max(axis=0), 1.0)).max())


@pytest.fixture(scope="module")
def fault_d(cfg):
    return disturbance(phase_drop(STEPS, 300, STEPS, 1.0), cfg.drive)


def test_off_is_the_paper_cascade(cfg, eta0, fault_d):
    """K_ff = 0 builds the paper's expression graph: every path gives P* = i_dc v_ref exactly."""
    off = cfg.replace(controller=replace(cfg.controller, K_ff=0.0))
    # the same SX graph (printed expression), hence the committed metrics bit for bit
    assert str(closed_loop_function(off).call([ca.SX.sym("e", 10), ca.SX.sym("u", 2), ca.SX.sym("d", 3)])) \
        == str(closed_loop_function(Config()).call([ca.SX.sym("e", 10), ca.SX.sym("u", 2), ca.SX.sym("d", 3)]))
    paths = _paths(off, eta0, fault_d)
    ref = simulate(Config(), eta0, fault_d)
    k = SIGNALS.index("p_ref")
    for name, run in paths.items():
        assert _rel(run["eta"], ref["eta"]) < 1e-12, name
        assert np.array_equal(run["signals"][:, k], run["eta"][:-1, 5] * cfg.drive.v_ref), name


def test_on_three_paths_agree_and_it_acts(cfg, eta0, fault_d):
    on = cfg.replace(controller=replace(cfg.controller, K_ff=1.0))
    paths = _paths(on, eta0, fault_d)
    ref = paths["casadi"]
    for name in ("torch", "numpy"):
        assert _rel(paths[name]["eta"], ref["eta"]) < 1e-11, name
        assert np.allclose(paths[name]["signals"], ref["signals"], rtol=1e-11, atol=1e-6), name
    # the steady state is the paper's (the term is zero there) ...
    assert np.allclose(operating_point(on), eta0, rtol=1e-9, atol=1e-6)
    # ... but in the fault the reference carries the present load power
    paper = simulate(cfg, eta0, fault_d)
    k = SIGNALS.index("p_ref")
    assert np.abs(ref["signals"][300:, k] - paper["signals"][300:, k]).max() > 1e3  # W
    p, c = on.drive, on.controller
    i_dc_cap = c.i_dc_cap_factor * p.i_max
    assert np.abs(ref["signals"][:, k]).max() <= i_dc_cap * p.v_ref * (1 + 1e-12)


def test_ff_gain_is_a_config_key(tmp_path):
    path = tmp_path / "ff.toml"
    path.write_text("[controller]\nK_ff = 0.5\n")
    assert load_config(path).controller.K_ff == 0.5
    path.write_text("[controller]\nK_ff = -1\n")
    with pytest.raises(ValueError, match="controller.K_ff"):
        load_config(path)


def test_signals_function_carries_the_option(cfg, eta0, fault_d):
    on = cfg.replace(controller=replace(cfg.controller, K_ff=1.0))
    run = simulate(on, eta0, fault_d)
    k = 450
    s = np.asarray(signals_function(on)(run["eta"][k], np.zeros(2), fault_d[k])).ravel()
    assert np.allclose(s, run["signals"][k], rtol=1e-13, atol=1e-9)


def test_linearisation_carries_the_feedforward(cfg, tmp_path, capsys):
    """afe tune analyses the cascade with the option: the DC loop changes, the inner current loop holds P*."""
    import warnings

    from afe.cli import main
    from ocp.analysis.tuning import analyse

    on = cfg.replace(controller=replace(cfg.controller, K_ff=1.0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        r0, r1 = analyse(cfg).report["loops"], analyse(on).report["loops"]
    assert abs(r1["dc"]["exact"]["phase_margin_deg"] - r0["dc"]["exact"]["phase_margin_deg"]) > 0.1
    # i* held: the d and q loops of the inner current loop stay alike, as for the paper's cascade
    assert r1["current"]["exact"]["phase_margin_deg"] == pytest.approx(
        r1["current"]["exact_q"]["phase_margin_deg"], abs=0.5)
    assert r1["current"]["exact"]["step"]["rise_time_s"] > 0
    path = tmp_path / "ff.toml"
    path.write_text("[controller]\nK_ff = 1.0\n")
    assert main(["tune", "--config", str(path), "--no-plots", "--out", str(tmp_path / "t")]) == 0
    assert "K_ff = 1\n" in capsys.readouterr().out
    assert main(["tune", "--check", str(path)]) == 0
