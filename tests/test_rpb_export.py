"""The CasADi rebuild gives the torch controller's u and trajectory to 1e-9 relative (float64); the generated C gives
the CasADi u to 1e-12 over a fault and the torch step's u on the same inputs to 1e-12 relative."""

import numpy as np
import pytest
import torch

from ocp.model.params import Config, RenParams
from ocp.model.scenarios import disturbance, phase_drop
from rpb.export import run_rpb
from rpb.imc import RpbModel, make_batch, make_step, rollout
from rpb.ren import ContractingREN, L2GainREN


@pytest.mark.parametrize("gamma, inputs", [(0.0, "alphabeta"), (1.0, "alphabeta"), (0.0, "dq")])
def test_torch_and_casadi_agree_over_a_fault(eta0, gamma, inputs):
    # default dimensions, weights large enough to act strongly; the contracting REN, the L2-gain REN, dq inputs
    cfg = Config(rpb=RenParams(init_std=0.3, gamma=gamma, inputs=inputs))
    model = RpbModel(cfg, seed=1)
    assert isinstance(model.ren, L2GainREN if gamma > 0 else ContractingREN)
    prof = phase_drop(600, 100, 400, 0.8, "phase_a" if inputs == "dq" else "phase_c")
    with torch.no_grad():
        r = rollout(model, make_batch(cfg, [prof], eta0), make_step(cfg), keep=True)
    res = run_rpb(cfg, prof, eta0, model=model)
    u_t, eta_t = r.u[:, 0].numpy(), r.eta[:, 0].numpy()
    assert np.abs(u_t).max() > 0.05  # the controller does act
    scale_u = np.abs(u_t).max()
    assert np.abs(res["u"] - u_t).max() <= 1e-9 * scale_u
    scale_eta = np.maximum(np.abs(eta_t).max(axis=0), 1e-6)
    assert np.all(np.abs(res["eta"] - eta_t).max(axis=0) <= 1e-9 * scale_eta)
    assert res["signals"].shape[0] == 600 and res["step_time"].shape == (600,)
    assert np.all(res["step_time"] > 0)


def _rows(a: np.ndarray) -> torch.Tensor:
    """(T, k) -> the feature-major (k, T) tensor of the torch step."""
    return torch.tensor(np.asarray(a, dtype=float).T)


def test_generated_c_gives_the_casadi_and_torch_u_over_a_fault(eta0):
    from ocp.runtime import codegen
    from rpb.export import controller_function

    if codegen.compiler() is None:
        pytest.skip("no C compiler: the Python path runs instead")
    cfg = Config(rpb=RenParams(init_std=0.3))
    model = RpbModel(cfg, seed=1)
    prof = phase_drop(600, 100, 400, 0.8)
    ref = run_rpb(cfg, prof, eta0, model=model, path="python")
    res = run_rpb(cfg, prof, eta0, model=model, path="c")
    assert np.abs(ref["u"]).max() > 0.05
    assert np.array_equal(res["u"], ref["u"]) and np.array_equal(res["eta"], ref["eta"])  # bit for bit
    assert res["step_time_c"].shape == (600,) and np.all(res["step_time_c"] > 0) and "step_time_c" not in ref
    # the controller's inputs at every step: its internal model and REN state, replayed on CasADi's VM
    f, n = controller_function(model, cfg), model.ren.n_states
    res["d_nom"] = disturbance(prof, cfg.drive, nominal=True)
    res["hat"], res["x"] = np.zeros((600, 10)), np.zeros((600, n))
    hat, x = eta0.copy(), np.zeros(n)
    for t in range(600):
        res["hat"][t], res["x"][t] = hat, x
        _, x, hat = (np.asarray(v).ravel() for v in f(res["eta"][t], hat, x, res["d"][t], res["d_nom"][t],
                                                      res["sigma"][t]))
    # the torch step, on the controller inputs of every step at once (a batch of 600), gives the same u
    step = make_step(cfg)
    with torch.no_grad():
        _, _, _, u_t, _ = step(_rows(res["eta"][:-1]), _rows(res["hat"]), _rows(res["x"]), _rows(res["d"])[None],
                               _rows(res["d_nom"])[None], _rows(res["sigma"][:, None])[None],
                               model.ren.matrices().as_tuple(), tuple(model.mlp.params()))
    assert np.abs(u_t[0].numpy().T - res["u"]).max() <= 1e-12 * np.abs(res["u"]).max()


def test_dq_inputs_are_rotation_equivariant(eta0):
    """Rotating the whole grid (and so the nominal frame) rotates rPB's u with it: the dq controller reads
    only relative angles. The alpha-beta controller of the paper does not."""
    from ocp.model.steady_state import rotate_currents

    prof = phase_drop(400, 100, 300, 0.9, "phase_b")
    angle = 2 * np.pi / 3
    rot = torch.tensor([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    spread = {}
    for inputs in ("alphabeta", "dq"):
        cfg = Config(rpb=RenParams(init_std=0.3, inputs=inputs))
        model = RpbModel(cfg, seed=2).double()
        batch = make_batch(cfg, [prof], eta0)
        d, dn = batch.d.clone(), batch.d_nom.clone()
        d[:, 1:3], dn[:, 1:3] = torch.einsum("ij,tjb->tib", rot, d[:, 1:3]), torch.einsum("ij,tjb->tib", rot, dn[:, 1:3])
        e0 = torch.from_numpy(rotate_currents(eta0, angle)).reshape(10, 1)
        turned = type(batch)(d, dn, batch.sigma, e0)
        with torch.no_grad():
            u = rollout(model, batch, make_step(cfg), keep=True).u[:, 0]
            u_rot = rollout(model, turned, make_step(cfg), keep=True).u[:, 0]
        assert u.abs().max() > 0.05
        spread[inputs] = float((u_rot - u @ rot.T).abs().max() / u.abs().max())
    assert spread["dq"] < 1e-9 < 1e-2 < spread["alphabeta"]
