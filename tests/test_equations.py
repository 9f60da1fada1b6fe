"""The three evaluation paths of the closed loop agree; the torch path is autograd-safe."""

import numpy as np
import pytest
import torch

from ocp.model.backends import NUMPY
from ocp.model.closed_loop import closed_loop_function, signals_function, simulate, step, torch_signals, torch_step
from ocp.model.scenarios import disturbance
from ocp.model.scenarios import test_profile as paper_profile


def _rel_err(a: np.ndarray, ref: np.ndarray) -> np.ndarray:
    # per-state scale: states such as e_f sit at 0 in steady state
    scale = np.maximum(np.abs(ref).max(axis=0), 1.0)
    return np.abs(a - ref) / scale


@pytest.fixture(scope="module")
def test_run(cfg, eta0):
    d = disturbance(paper_profile(cfg), cfg.drive)
    return d, simulate(cfg, eta0, d)


def test_paths_agree_over_test_profile(cfg, eta0, test_run):
    d, ref = test_run
    assert d.shape[0] == 10_000
    x = torch.tensor(eta0[None])
    u = torch.zeros(1, 2, dtype=torch.float64)
    dt = torch.tensor(d)
    xs, y, ys = [x], list(eta0), [eta0]
    for k in range(d.shape[0]):
        x = torch_step(x, u, dt[k:k + 1], cfg)
        xs.append(x)
        y, _ = step(y, [0.0, 0.0], list(d[k]), cfg, NUMPY)
        ys.append(np.array(y))
    assert _rel_err(torch.cat(xs).numpy(), ref["eta"]).max() < 1e-9
    assert _rel_err(np.array(ys), ref["eta"]).max() < 1e-9


def test_mapaccum_equals_stepwise_casadi(cfg, eta0, test_run):
    d, ref = test_run
    f = closed_loop_function(cfg)
    x = eta0
    for k in range(500):
        x = np.asarray(f(x, np.zeros(2), d[k])).ravel()
    assert _rel_err(x[None], ref["eta"][500][None]).max() < 1e-12


def test_torch_signals_match_casadi(cfg, eta0, test_run):
    d, ref = test_run
    k = np.arange(250, 2500, 7)
    eta = torch.tensor(ref["eta"][k])
    _, sig = torch_signals(eta, torch.zeros(len(k), 2, dtype=torch.float64), torch.tensor(d[k]), cfg)
    sref = np.asarray(signals_function(cfg).map(len(k))(ref["eta"][k].T, np.zeros((2, len(k))), d[k].T)).T
    assert np.allclose(sig.numpy(), sref, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gradients_finite_at_singular_points(cfg, eta0, dtype):
    """|m| = 0, |v_g| = 0, and states on clamp boundaries give finite gradients."""
    c = cfg.controller
    base = torch.tensor(eta0, dtype=dtype).repeat(4, 1)
    base[1, 6] = c.xi_i_max          # current integrator on its clamp
    base[2, 4] = cfg.drive.tau_max   # speed integrator on its clamp
    base[3, 1] = 1.0                 # near-empty DC link: i_dc cap hits 0 clamp region
    eta = base.clone().requires_grad_(True)
    d = torch.tensor([[cfg.drive.tau_l, 0.0, 0.0], [cfg.drive.tau_l, 3150.0, 0.0],
                      [cfg.drive.tau_l, 0.0, 3150.0], [cfg.drive.tau_l, 0.0, 0.0]], dtype=dtype)
    # u chosen so that m_b + u = 0 exactly in row 0 (the saturation's singular point)
    with torch.no_grad():
        _, sig = torch_signals(base, torch.zeros(4, 2, dtype=dtype), d, cfg)
    u = (-sig[:, 3:5]).clone().requires_grad_(True)
    nxt = torch_step(eta, u, d, cfg)
    nxt.sum().backward()
    assert torch.isfinite(eta.grad).all()
    assert torch.isfinite(u.grad).all()


def test_float32_path_close_to_float64(cfg, eta0, test_run):
    d, ref = test_run
    x = torch.tensor(eta0[None], dtype=torch.float32)
    u = torch.zeros(1, 2)
    dt = torch.tensor(d, dtype=torch.float32)
    for k in range(400):
        x = torch_step(x, u, dt[k:k + 1], cfg)
    assert np.allclose(x.double().numpy()[0], ref["eta"][400], rtol=1e-3, atol=1e-1)


def test_simulate_rejects_bad_shapes(cfg, eta0):
    with pytest.raises(ValueError, match=r"d must have shape \(T, 3\)"):
        simulate(cfg, eta0, np.zeros((10, 2)))
    with pytest.raises(ValueError, match=r"u must have shape \(10, 2\)"):
        simulate(cfg, eta0, np.zeros((10, 3)), np.zeros((9, 2)))
