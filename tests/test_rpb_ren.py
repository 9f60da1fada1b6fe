"""M_2 and M_inf: the REN's certificate, contraction, decay, the exact equilibrium layer; the MLP's bound;
the L2-gain REN's robustness LMI, gain bound and contraction."""

import math

import pytest
import torch

from rpb.ren import ContractingREN, L2GainREN, RenMatrices, ren_cell, ren_step, slow_poles


def make_ren(seed, n=6, q=5, n_in=3, n_out=2, std=0.5):
    return ContractingREN(n_in, n_out, n, q, 1e-3, std, torch.Generator().manual_seed(seed))


def contraction_lmi(ren):
    """The contraction LMI of Revay et al. (2023), eq. (23), assembled from the derived matrices."""
    b = ren.lmi_blocks()
    E, F, B1, P, C1, lam, D11 = (b[k] for k in ("E", "F", "B1", "P", "C1", "Lambda", "D11"))
    W = 2 * torch.diag(lam) - D11 - D11.T
    return torch.cat([torch.cat([E + E.T - P, -C1.T, F.T], 1),
                      torch.cat([-C1, W, B1.T], 1),
                      torch.cat([F, B1, P], 1)], 0)


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("dims", [(6, 5), (22, 22), (3, 8)])
def test_lmi_holds_for_random_parameters(seed, dims):
    ren = make_ren(seed, *dims, std=1.0)
    with torch.no_grad():
        M = contraction_lmi(ren)
        assert torch.allclose(M, ren.lmi_blocks()["H"], atol=1e-12)
        assert torch.linalg.eigvalsh(0.5 * (M + M.T)).min() > 0
        D11 = ren.lmi_blocks()["D11"]
        assert torch.all(torch.triu(D11) == 0)  # strictly lower: the equilibrium layer is explicit
        assert torch.all(ren.lmi_blocks()["Lambda"] > 0)


def rollout_ren(ren, x0, u):
    m = ren.matrices()
    x, ys = x0, []
    for t in range(u.shape[0]):
        x, y = ren_step(m, x, u[t])
        ys.append(y)
    return x, torch.stack(ys)


@pytest.mark.parametrize("kind,seed", [("contracting", s) for s in range(3)] + [("l2 gain 0.5", s) for s in range(2)])
def test_trajectories_from_different_states_converge(kind, seed):
    ren = make_ren(seed) if kind == "contracting" else make_gain_ren(seed, 0.5)
    g = torch.Generator().manual_seed(100 + seed)
    u = torch.randn(400, ren.n_in, 1, generator=g, dtype=torch.float64)
    x0 = 3.0 * torch.randn(6, 2, generator=g, dtype=torch.float64)
    with torch.no_grad():
        xs, ys = rollout_ren(ren, x0, u.expand(-1, -1, 2).contiguous())
    gap0 = (x0[:, 0] - x0[:, 1]).norm()
    assert (xs[:, 0] - xs[:, 1]).norm() < 1e-6 * gap0
    assert (ys[-1, :, 0] - ys[-1, :, 1]).abs().max() < 1e-6


def test_zero_input_output_decays():
    ren = make_ren(7)
    x0 = 5.0 * torch.randn(6, 4, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    with torch.no_grad():
        x, ys = rollout_ren(ren, x0, torch.zeros(400, 3, 4, dtype=torch.float64))
    assert ys[0].abs().max() > 1e-2
    assert ys[-1].abs().max() < 1e-8 and x.abs().max() < 1e-8


def test_zero_state_zero_input_gives_exact_zero():
    ren = make_ren(3)
    with torch.no_grad():
        x, ys = rollout_ren(ren, torch.zeros(6, 2, dtype=torch.float64), torch.zeros(5, 3, 2, dtype=torch.float64))
    assert torch.all(ys == 0) and torch.all(x == 0)


def test_ren_cell_exact_and_gradient():
    ren = make_ren(0, n=4, q=7)
    m = ren.matrices()
    g = torch.Generator().manual_seed(0)
    x = torch.randn(4, 5, generator=g, dtype=torch.float64, requires_grad=True)
    u = torch.randn(3, 5, generator=g, dtype=torch.float64, requires_grad=True)
    with torch.no_grad():
        # the equilibrium by fixed-point iteration: D11 is strictly lower, so q iterations are exact
        b = m.pre @ torch.cat([x, u])
        w = torch.zeros(7, 5, dtype=torch.float64)
        for _ in range(7):
            w = torch.tanh(b + m.D11 @ w)
        assert (ren_cell(m, x, u) - m.post @ torch.cat([x, w, u])).abs().max() < 1e-14
    pre, D, post = (t.detach().clone().requires_grad_() for t in m.as_tuple())
    assert torch.autograd.gradcheck(lambda x, u, pre, D, post: ren_cell(RenMatrices(pre, torch.tril(D, -1), post), x, u),
                                    (x, u, pre, D, post))


def test_slow_init_gives_the_prescribed_poles_and_stays_contracting():
    n, q, eps = 8, 6, 1e-3
    a = slow_poles(n, 10.0, 400.0)
    tau = -1.0 / torch.log(a)
    assert torch.allclose(tau[[0, -1]], torch.tensor([10.0, 400.0], dtype=tau.dtype))
    assert torch.allclose(tau[1:] / tau[:-1], (tau[1] / tau[0]).expand(n - 1))  # log-spaced
    gen = torch.Generator().manual_seed(0)
    exact = ContractingREN(3, 2, n, q, eps, 0.5, gen, slow=(10.0, 400.0, 1e-12))
    with torch.no_grad():
        m, b = exact.matrices(), exact.lmi_blocks()
        # E = I, F = diag(a): n decoupled filters; neither the neurons nor the state feed each other
        assert torch.allclose(m.post[2:, :n], torch.diag(a), atol=1e-9)
        assert torch.abs(b["B1"]).max() < 1e-9 and torch.abs(b["C1"]).max() < 1e-9
        # unit DC gain: B2 is scaled by 1 - a, so x settles at the input for a constant input
        gain = torch.linalg.solve(torch.eye(n, dtype=a.dtype) - m.post[2:, :n], m.post[2:, n + q:])
        assert torch.allclose(gain, exact.B2 / (1 - a)[:, None], atol=1e-7)
    ren = ContractingREN(3, 2, n, q, eps, 0.5, torch.Generator().manual_seed(1), slow=(10.0, 400.0, 2e-3))
    with torch.no_grad():
        M = contraction_lmi(ren)
        assert torch.linalg.eigvalsh(0.5 * (M + M.T)).min() > 0
        poles = torch.linalg.eigvals(ren.matrices().post[2:, :n]).abs()
    assert poles.max() > math.exp(-1.0 / 50.0)  # slow modes survive the random part


# (n, q, m, p): the model's 15 -> 2 (p < m), p > m, p = m, and the default dimensions
GAIN_DIMS = [(6, 5, 15, 2), (4, 3, 2, 3), (3, 4, 2, 2), (22, 22, 15, 2)]


def make_gain_ren(seed, gamma, n=6, q=5, n_in=15, n_out=2, std=0.5):
    return L2GainREN(n_in, n_out, n, q, 1e-3, std, torch.Generator().manual_seed(seed), gamma=gamma)


def gain_lmi(ren, gamma):
    """The robustness LMI of Revay et al. (2023) for (Q, S, R) = (-(1/gamma) I, 0, gamma I), assembled from
    the derived implicit matrices, blocks (x, w, u, x_next).

    The dissipation inequality ``V(x_next) - V(x) <= gamma |u|^2 - |y|^2 / gamma`` with the storage
    ``V = x'E'P^-1 E x``, the tanh sector multiplier ``2 w'(Lambda v - Lambda w) >= 0`` and
    ``E'P^-1 E >= E + E' - P``, Schur-complemented in P.
    """
    b = ren.lmi_blocks()
    E, F, B1, P, C1, lam, D11, D22 = (b[k] for k in ("E", "F", "B1", "P", "C1", "Lambda", "D11", "D22"))
    B2, C2, D21, D12 = ren.B2, ren.C2, ren.D21, ren.D12
    n, m, p = F.shape[0], B2.shape[1], C2.shape[0]
    W = 2 * torch.diag(lam) - D11 - D11.T

    def zeros(r, c):
        return torch.zeros(r, c, dtype=F.dtype)

    L = torch.cat([torch.cat([E + E.T - P, -C1.T, zeros(n, m), F.T], 1),
                   torch.cat([-C1, W, -D12, B1.T], 1),
                   torch.cat([zeros(m, n), -D12.T, gamma * torch.eye(m, dtype=F.dtype), B2.T], 1),
                   torch.cat([F, B1, B2, P], 1)], 0)
    out = torch.cat([C2, D21, D22, zeros(p, n)], 1)  # y = C2 x + D21 w + D22 u
    return L - out.T @ out / gamma


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("dims", GAIN_DIMS)
@pytest.mark.parametrize("gamma", [0.1, 1.0, 10.0])
def test_gain_lmi_holds_for_random_parameters(seed, dims, gamma):
    n, q, m, p = dims
    ren = make_gain_ren(seed, gamma, n, q, m, p, std=1.0)
    with torch.no_grad():
        M = gain_lmi(ren, gamma)
        ev = torch.linalg.eigvalsh(0.5 * (M + M.T))
        assert ev.min() >= -1e-12 * ev.abs().max()
        # the check has teeth: the same matrices fail the LMI of half the gain
        M_half = gain_lmi(ren, gamma / 2)
        assert torch.linalg.eigvalsh(0.5 * (M_half + M_half.T)).min() < -1e-4
        b = ren.lmi_blocks()
        assert b["D22"].shape == (p, m) and torch.linalg.matrix_norm(b["D22"], 2) < gamma
        assert torch.linalg.eigvalsh(b["H"]).min() > 0  # the contraction LMI (H itself) holds too
        assert torch.all(torch.triu(b["D11"]) == 0) and torch.all(b["Lambda"] > 0)


@pytest.mark.parametrize("gamma", [0.1, 1.0, 5.0])
@pytest.mark.parametrize("seed", range(2))
def test_gain_bound_on_random_inputs(gamma, seed):
    ren = make_gain_ren(seed, gamma)
    g = torch.Generator().manual_seed(50 + seed)
    # white inputs over four decades of amplitude (tanh linear to saturated), half of them random walks
    u = torch.randn(200, 15, 32, generator=g, dtype=torch.float64) * torch.logspace(-2, 2, 32, dtype=torch.float64)
    u[:, :, 16:] = torch.cumsum(u[:, :, 16:], 0) / 10
    with torch.no_grad():
        _, y = rollout_ren(ren, torch.zeros(6, 32, dtype=torch.float64), u)
    assert torch.all((y ** 2).sum((0, 1)) <= gamma ** 2 * (u ** 2).sum((0, 1)))


@pytest.mark.parametrize("gamma", [0.1, 1.0])
def test_gain_bound_against_gradient_ascent_on_the_input(gamma):
    """Inputs tuned to maximise |y| / |u| come close to gamma but do not exceed it."""
    ren = make_gain_ren(0, gamma).requires_grad_(False)
    u = torch.randn(40, 15, 4, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    u.requires_grad_(True)
    opt = torch.optim.Adam([u], lr=0.05)
    for _ in range(40):
        _, y = rollout_ren(ren, torch.zeros(6, 4, dtype=torch.float64), u)
        ratio = ((y ** 2).sum((0, 1)) / (u ** 2).sum((0, 1))).sqrt() / gamma
        assert torch.all(ratio <= 1.0)
        opt.zero_grad()
        (-ratio.sum()).backward()
        opt.step()
    assert ratio.max() > 0.8


def test_gain_ren_rejects_a_nonpositive_gamma():
    with pytest.raises(ValueError, match="gamma = 0.0 must be > 0"):
        make_gain_ren(0, 0.0)
