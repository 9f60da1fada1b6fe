"""M_2: a contracting recurrent equilibrium network (REN), direct parametrisation.

Revay, Wang and Manchester, "Recurrent Equilibrium Networks", IEEE TAC 2023,
Section V (contracting REN, no bias terms). The model is

    E x_{t+1}   = F x_t + B1 w_t + B2 u_t
    Lambda v_t  = C1 x_t + D11 w_t + D12 u_t,     w_t = tanh(v_t)
    y_t         = C2 x_t + D21 w_t + D22 u_t

with x (n states), w, v (q neurons), u (inputs), y (outputs). The free
parameters are ``X`` ((2n+q) x (2n+q)), ``Y`` (n x n), ``B2``, ``C2``,
``D21``, ``D22``, ``D12``. With ``H = X'X + eps I`` split as

    H = [[H11, H12, H13], [H21, H22, H23], [H31, H32, H33]]   (blocks n, q, n)

we set ``P = H33``, ``F = H31``, ``B1 = H32``, ``C1 = -H21``,
``E = (H11 + P + Y - Y')/2``, ``Lambda = diag(H22)/2`` and
``D11 = -tril(H22, -1)``. Then ``H`` *is* the contraction LMI of the paper
(eq. (23) with the metric P), so the REN is contracting for every value of
the free parameters; D11 strictly lower triangular makes the equilibrium
layer explicit (neuron i depends on neurons < i only). No biases: zero input
from zero state gives zero output, and with contraction every trajectory
under zero input converges to that one, so the output is in l_2 when the
input is.

The output at t uses the state at t (``y_t`` from ``x_t``), the form the
certificate covers.

:class:`L2GainREN` is the robust parametrisation of the same section for
the supply ``(Q, S, R) = (-(1/gamma) I, 0, gamma I)``: ``D22`` is derived
(norm < gamma) and ``H`` gains a correction term, so that the REN is
contracting *and* has the l_2 gain bound ``|y|_2 <= gamma |u|_2`` from zero
state. Both share the split of ``H`` (:func:`h_blocks`) and the explicit
form (:func:`explicit_matrices`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial
from typing import Callable

import torch
from torch import Tensor, nn

__all__ = ["RenMatrices", "h_blocks", "explicit_matrices", "ContractingREN", "L2GainREN", "slow_poles", "slow_X",
           "ren_cell", "ren_step"]


@dataclass(frozen=True)
class RenMatrices:
    """Derived matrices of one rollout, in the explicit form used per step.

    ``pre = Lambda^-1 [C1, D12]`` (q, n+m) gives the neurons' pre-activations
    from ``[x, u]``; ``D11 = Lambda^-1 D11`` (q, q, strictly lower);
    ``post = [[C2, D21, D22], [E^-1 F, E^-1 B1, E^-1 B2]]`` (p+n, n+q+m) gives
    ``[y, x_next]`` from ``[x, w, u]`` (one matrix product per stage).
    """

    pre: Tensor
    D11: Tensor
    post: Tensor

    def as_tuple(self) -> tuple[Tensor, Tensor, Tensor]:
        return (self.pre, self.D11, self.post)


def h_blocks(H: Tensor, Y: Tensor) -> dict[str, Tensor]:
    """The implicit-form matrices of Section V from ``H`` and the free ``Y``.

    Parameters
    ----------
    H : (2n+q, 2n+q) symmetric positive definite, blocks n, q, n
    Y : (n, n)

    Returns
    -------
    ``H`` itself and ``E`` (n, n), ``F`` (n, n), ``B1`` (n, q), ``P`` (n, n), ``C1`` (q, n),
    ``Lambda`` (q,) and ``D11`` (q, q, strictly lower triangular).
    """
    n = Y.shape[0]
    q = H.shape[0] - 2 * n
    H11, H21, H22 = H[:n, :n], H[n:n + q, :n], H[n:n + q, n:n + q]
    H31, H32, P = H[n + q:, :n], H[n + q:, n:n + q], H[n + q:, n + q:]
    E = 0.5 * (H11 + P + Y - Y.T)
    return {"H": H, "E": E, "F": H31, "B1": H32, "P": P, "C1": -H21,
            "Lambda": 0.5 * torch.diagonal(H22), "D11": -torch.tril(H22, -1)}


def explicit_matrices(b: dict[str, Tensor], B2: Tensor, C2: Tensor, D21: Tensor, D22: Tensor,
                      D12: Tensor) -> RenMatrices:
    """The explicit form of one rollout from the blocks of :func:`h_blocks` and the other matrices.

    ``B2`` (n, m), ``C2`` (p, n), ``D21`` (p, q), ``D22`` (p, m), ``D12`` (q, m); differentiable in all.
    """
    # one solve for [F, B1, B2]: E is invertible because E + E' > P > 0 (H > 0)
    sol = torch.linalg.solve(b["E"], torch.cat([b["F"], b["B1"], B2], dim=1))
    inv_lam = (1.0 / b["Lambda"])[:, None]
    pre = inv_lam * torch.cat([b["C1"], D12], dim=1)
    post = torch.cat([torch.cat([C2, D21, D22], dim=1), sol], dim=0)
    return RenMatrices(pre=pre, D11=inv_lam * b["D11"], post=post)


def slow_poles(n: int, tau_min: float, tau_max: float) -> Tensor:
    """(n,) poles ``a_k = exp(-1 / tau_k)``, ``tau_k`` log-spaced over ``[tau_min, tau_max]`` steps."""
    tau = torch.logspace(math.log10(tau_min), math.log10(tau_max), n, dtype=torch.float64)
    return torch.exp(-1.0 / tau)


def slow_X(a: Tensor, n_neurons: int, eps: float) -> Tensor:
    """The ``X`` whose ``H = X'X + eps I`` gives ``E = I``, ``F = diag(a)``, ``Lambda = I`` and
    ``B1 = C1 = D11 = 0``: n decoupled first-order filters with the poles ``a`` (each ``|a_k| < 1 - eps``).

    ``H`` is ``I`` but for ``H22 = 2 I`` and ``H31 = H13 = diag(a)``; ``X`` is its Cholesky factor
    (of ``H - eps I``), transposed.
    """
    n, q = a.shape[0], n_neurons
    H = torch.eye(2 * n + q, dtype=a.dtype)
    H[n:n + q, n:n + q] *= 2.0
    H[n + q:, :n] = torch.diag(a)
    H[:n, n + q:] = torch.diag(a)
    return torch.linalg.cholesky(H - eps * torch.eye(2 * n + q, dtype=a.dtype)).T


def _free(std: float, generator: torch.Generator, dtype: torch.dtype, *shape: int) -> nn.Parameter:
    """A free parameter drawn as ``std`` N(0, 1), in the generator's order of calls."""
    return nn.Parameter(std * torch.randn(*shape, generator=generator, dtype=dtype))


def _init_shared(ren: nn.Module, n_in: int, n_out: int, n: int, q: int, eps: float,
                 free: Callable[..., nn.Parameter]) -> None:
    """The dimensions and the free parameters both RENs draw first, in this order: X, Y, B2, C2, D21."""
    ren.n_in, ren.n_out, ren.n_states, ren.n_neurons, ren.eps = n_in, n_out, n, q, eps
    ren.X = free(2 * n + q, 2 * n + q)
    ren.Y = free(n, n)
    ren.B2 = free(n, n_in)
    ren.C2 = free(n_out, n)
    ren.D21 = free(n_out, q)


class ContractingREN(nn.Module):
    """Contracting REN with the direct parametrisation of Revay et al. (2023), Section V.

    Parameters
    ----------
    n_in, n_out : input and output dimensions
    n_states, n_neurons : n and q
    eps : the margin in ``H = X'X + eps I``
    init_std : standard deviation of the initial free parameters
    generator : RNG of the initialisation (reproducible for a seed)
    dtype : parameter dtype (float64 throughout the project)
    slow : ``(tau_min, tau_max, std)`` or None. With it, ``X`` starts at :func:`slow_X` of
        :func:`slow_poles` plus ``std`` times the random draw (``Y`` is the draw times ``std``) and each row
        of ``B2`` is scaled by ``1 - a_k``: the REN starts as low-pass filters of unit DC gain with time
        constants of ``tau_min`` to ``tau_max`` steps. The random init (None) gives time constants of a
        few steps, and training from it keeps them there: a state that must ramp over a fault of
        hundreds of steps is then out of reach. Contraction holds either way (``H > 0`` by construction).
    """

    def __init__(self, n_in: int, n_out: int, n_states: int, n_neurons: int, eps: float, init_std: float,
                 generator: torch.Generator, dtype: torch.dtype = torch.float64,
                 slow: tuple[float, float, float] | None = None) -> None:
        super().__init__()
        n, q = n_states, n_neurons
        free = partial(_free, init_std, generator, dtype)
        _init_shared(self, n_in, n_out, n, q, eps, free)
        self.D22 = free(n_out, n_in)
        self.D12 = free(q, n_in)
        if slow is not None:
            tau_min, tau_max, std = slow
            a = slow_poles(n, tau_min, tau_max)
            with torch.no_grad():
                self.X.copy_(slow_X(a, q, eps) + (std / init_std) * self.X)
                self.Y.mul_(std / init_std)
                self.B2.mul_((1.0 - a)[:, None].to(dtype))

    def lmi_blocks(self) -> dict[str, Tensor]:
        """The implicit-form matrices ``E, F, B1, P, C1, Lambda (q,), D11`` and ``H`` itself (:func:`h_blocks`)."""
        eye = torch.eye(2 * self.n_states + self.n_neurons, dtype=self.X.dtype)
        return h_blocks(self.X.T @ self.X + self.eps * eye, self.Y)

    def matrices(self) -> RenMatrices:
        """Explicit-form matrices, built once per rollout (differentiable in the parameters)."""
        return explicit_matrices(self.lmi_blocks(), self.B2, self.C2, self.D21, self.D22, self.D12)


class L2GainREN(nn.Module):
    """REN with the l_2 gain bound ``gamma``: Revay et al. (2023), Section V, the robust parametrisation
    for ``(Q, S, R) = (-(1/gamma) I, 0, gamma I)``.

    From zero state, ``sum_t |y_t|^2 <= gamma^2 sum_t |u_t|^2`` for every input sequence, and the REN is
    contracting, for every value of the free parameters ``X`` ((2n+q) x (2n+q)), ``Y`` (n x n), ``B2``,
    ``C2``, ``D21``, ``D12`` (as in :class:`ContractingREN`) and ``X3``, ``Y3`` (d x d), ``Z3``
    (|p - m| x d), d = min(m, p). ``D22`` is not free but derived:

        M = X3'X3 + Y3 - Y3' + Z3'Z3 + eps I                                   (d x d)
        N = [(I - M)(I + M)^-1; -2 Z3 (I + M)^-1]        if p >= m           (p x m)
        N = [(I + M)^-1 (I - M), -2 (I + M)^-1 Z3']      if p < m
        D22 = gamma N                                   (|N| < 1, a Cayley transform)

    and, with ``G = [C2, D21, 0]`` (p x (2n+q)), ``K = [-C2'D22/gamma; -D21'D22/gamma - D12; B2]``
    ((2n+q) x m) and ``R_cal = gamma I - D22'D22/gamma`` (m x m, > 0 because |D22| < gamma),

        H = X'X + eps I + G'G/gamma + K R_cal^-1 K'

    is split as in :class:`ContractingREN` (:func:`h_blocks`). By a Schur complement this ``H`` makes the
    paper's robustness LMI hold (the dissipation inequality with the storage ``x'E'P^-1 E x``, the
    multiplier ``Lambda`` of the tanh sector and the supply ``gamma |u|^2 - |y|^2 / gamma``). ``H`` is
    still > 0 and still the contraction LMI of its blocks, so the REN is contracting as well.

    Parameters
    ----------
    n_in, n_out, n_states, n_neurons, eps, init_std, generator, dtype : as in :class:`ContractingREN`
    gamma : the l_2 gain bound (> 0)

    ``X3`` starts at the identity plus the random draw (``Y3``, ``Z3``: the draw), so that ``D22``
    starts near 0 (M near I), as in RobustNeuralNetworks.jl; from ``X3`` near 0, ``D22`` would start
    at the gain bound, where ``R_cal`` is singular and ``H`` huge.
    """

    def __init__(self, n_in: int, n_out: int, n_states: int, n_neurons: int, eps: float, init_std: float,
                 generator: torch.Generator, dtype: torch.dtype = torch.float64, *, gamma: float) -> None:
        super().__init__()
        if not gamma > 0:
            raise ValueError(f"gamma = {gamma!r} must be > 0")
        n, q, d = n_states, n_neurons, min(n_in, n_out)
        self.gamma = float(gamma)
        free = partial(_free, init_std, generator, dtype)
        _init_shared(self, n_in, n_out, n, q, eps, free)
        self.D12 = free(q, n_in)
        self.X3 = free(d, d)
        self.Y3 = free(d, d)
        self.Z3 = free(abs(n_out - n_in), d)
        with torch.no_grad():
            self.X3.add_(torch.eye(d, dtype=dtype))

    def d22(self) -> Tensor:
        """(p, m) feedthrough ``gamma N``, spectral norm < gamma."""
        d = self.X3.shape[0]
        eye = torch.eye(d, dtype=self.X3.dtype)
        M = self.X3.T @ self.X3 + self.Y3 - self.Y3.T + self.Z3.T @ self.Z3 + self.eps * eye
        if self.n_out >= self.n_in:
            # [(I - M); -2 Z3] (I + M)^-1, as the solve (I + M)' N' = [(I - M); -2 Z3]'
            N = torch.linalg.solve((eye + M).T, torch.cat([eye - M, -2.0 * self.Z3], dim=0).T).T
        else:
            N = torch.linalg.solve(eye + M, torch.cat([eye - M, -2.0 * self.Z3.T], dim=1))
        return self.gamma * N

    def lmi_blocks(self) -> dict[str, Tensor]:
        """The blocks of :func:`h_blocks` of the corrected ``H``, plus the derived ``D22`` (p, m)."""
        n, g = self.n_states, self.gamma
        D22 = self.d22()
        G = torch.cat([self.C2, self.D21, self.C2.new_zeros(self.n_out, n)], dim=1)
        K = torch.cat([-self.C2.T @ D22 / g, -self.D21.T @ D22 / g - self.D12, self.B2], dim=0)
        R_cal = g * torch.eye(self.n_in, dtype=D22.dtype) - D22.T @ D22 / g
        # K R_cal^-1 K' as V'V with R_cal = L L', V = L^-1 K': symmetric and PSD to rounding
        V = torch.linalg.solve_triangular(torch.linalg.cholesky(R_cal), K.T, upper=False)
        eye = torch.eye(K.shape[0], dtype=self.X.dtype)
        H = self.X.T @ self.X + self.eps * eye + G.T @ G / g + V.T @ V
        return {**h_blocks(H, self.Y), "D22": D22}

    def matrices(self) -> RenMatrices:
        """Explicit-form matrices, built once per rollout (differentiable in the parameters)."""
        b = self.lmi_blocks()
        return explicit_matrices(b, self.B2, self.C2, self.D21, b["D22"], self.D12)


def _forward_kernel(b: Tensor, D11: Tensor) -> Tensor:
    """``w`` (q, batch) from ``b`` (q, batch): neuron i uses the neurons before it only.

    Written with scalar coefficients ``D11[i, j]`` on contiguous rows so that,
    compiled, it is one fused, vectorised loop over the batch.
    """
    b_rows = b.unbind(0)
    ws: list[Tensor] = []
    for i in range(D11.shape[0]):
        v = b_rows[i]
        for j in range(i):
            v = v + D11[i, j] * ws[j]
        ws.append(torch.tanh(v))
    return torch.stack(ws, dim=0)


def _backward_kernel(w: Tensor, g_w: Tensor, D11: Tensor) -> Tensor:
    """``dL/dv`` (q, batch): ``g_v_i = (1 - w_i^2) (g_w_i + sum_{k>i} D11[k, i] g_v_k)``, last neuron first."""
    q = D11.shape[0]
    w_rows, g_rows = w.unbind(0), g_w.unbind(0)
    g_v: list[Tensor] = [w_rows[0]] * q
    for i in range(q - 1, -1, -1):
        g = g_rows[i]
        for k in range(i + 1, q):
            g = g + D11[k, i] * g_v[k]
        g_v[i] = (1.0 - w_rows[i] * w_rows[i]) * g
    return torch.stack(g_v, dim=0)


class _RenStep(torch.autograd.Function):
    """One explicit REN step, ``[y; x_next] = post [x; w; u]`` with ``w = tanh(pre [x; u] + D11 w)``,
    as a single autograd node.

    The equilibrium layer is exact: neuron by neuron, no fixed-point
    iteration (D11 strictly lower triangular); its backward is the
    implicit-function rule, solved by the reverse recursion (also exact).
    Tensors are feature-major, ``(features, batch)``. The node saves only
    ``[x; w; u]``: the backward reads ``w`` and rebuilds ``[x; u]`` from it,
    where autograd through the separate products would save ``[x; u]``,
    ``w`` and ``[x; w; u]`` (the saved activations of a long rollout outgrow
    the caches). Inside a ``torch.compile``-d step both recursions become
    fused kernels; eagerly they are the same operations, one small op per
    coefficient.
    """

    @staticmethod
    def forward(ctx, x: Tensor, u: Tensor, pre: Tensor, D11: Tensor,  # type: ignore[override]
                post: Tensor) -> Tensor:
        w = _forward_kernel(pre @ torch.cat([x, u], dim=0), D11)
        xwu = torch.cat([x, w, u], dim=0)
        ctx.save_for_backward(xwu, pre, D11, post)
        ctx.n = x.shape[0]
        return post @ xwu

    @staticmethod
    def backward(ctx, g_out: Tensor) -> tuple[Tensor, ...]:  # type: ignore[override]
        xwu, pre, D11, post = ctx.saved_tensors
        n, q = ctx.n, D11.shape[0]
        x, w, u = xwu[:n], xwu[n:n + q], xwu[n + q:]
        # the products' gradients as autograd forms them, so the rounding is the same
        g_xwu = post.T @ g_out
        g_v = _backward_kernel(w, g_xwu[n:n + q], D11)
        xu = torch.cat([x, u], dim=0)
        g_xu = pre.T @ g_v
        return (g_xwu[:n] + g_xu[:n], g_xwu[n + q:] + g_xu[n:], g_v @ xu.T,
                torch.tril(g_v @ w.T, -1), g_out @ xwu.T)


def ren_cell(m: RenMatrices, x: Tensor, u: Tensor) -> Tensor:
    """``[y; x_next]`` (p+n, batch) from ``x`` (n, batch) and ``u`` (m, batch), one autograd node (:class:`_RenStep`)."""
    return _RenStep.apply(x, u, m.pre, m.D11, m.post)


def ren_step(m: RenMatrices, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
    """One REN step, feature-major: ``(x (n, batch), u (m, batch)) -> (x_next (n, batch), y (p, batch))``."""
    out = ren_cell(m, x, u)
    p = m.post.shape[0] - x.shape[0]
    return out[p:], out[:p]
