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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

__all__ = ["RenMatrices", "ContractingREN", "slow_poles", "slow_X", "Equilibrium", "ren_pre", "ren_post", "ren_step"]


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
        self.n_in, self.n_out, self.n_states, self.n_neurons, self.eps = n_in, n_out, n, q, eps

        def free(*shape: int) -> nn.Parameter:
            return nn.Parameter(init_std * torch.randn(*shape, generator=generator, dtype=dtype))

        self.X = free(2 * n + q, 2 * n + q)
        self.Y = free(n, n)
        self.B2 = free(n, n_in)
        self.C2 = free(n_out, n)
        self.D21 = free(n_out, q)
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
        """The implicit-form matrices ``E, F, B1, P, C1, Lambda (q,), D11`` and ``H`` itself."""
        n, q = self.n_states, self.n_neurons
        eye = torch.eye(2 * n + q, dtype=self.X.dtype)
        H = self.X.T @ self.X + self.eps * eye
        H11, H21, H22 = H[:n, :n], H[n:n + q, :n], H[n:n + q, n:n + q]
        H31, H32, P = H[n + q:, :n], H[n + q:, n:n + q], H[n + q:, n + q:]
        E = 0.5 * (H11 + P + self.Y - self.Y.T)
        return {"H": H, "E": E, "F": H31, "B1": H32, "P": P, "C1": -H21,
                "Lambda": 0.5 * torch.diagonal(H22), "D11": -torch.tril(H22, -1)}

    def matrices(self) -> RenMatrices:
        """Explicit-form matrices, built once per rollout (differentiable in the parameters)."""
        b = self.lmi_blocks()
        # one solve for [F, B1, B2]: E is invertible because E + E' > P > 0 (H > 0)
        sol = torch.linalg.solve(b["E"], torch.cat([b["F"], b["B1"], self.B2], dim=1))
        inv_lam = (1.0 / b["Lambda"])[:, None]
        pre = inv_lam * torch.cat([b["C1"], self.D12], dim=1)
        post = torch.cat([torch.cat([self.C2, self.D21, self.D22], dim=1), sol], dim=0)
        return RenMatrices(pre=pre, D11=inv_lam * b["D11"], post=post)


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


class Equilibrium:
    """The explicit equilibrium layer ``w = tanh(b + D11 w)``, D11 strictly lower triangular.

    Exact: neuron by neuron, no fixed-point iteration. The backward pass is the
    implicit-function rule, solved by the reverse recursion (also exact).
    Tensors are neuron-major, ``(q, batch)``. Inside a ``torch.compile``-d
    step both recursions become fused kernels; eagerly they are the same
    operations, one small op per coefficient.
    """

    def __init__(self) -> None:
        class _Fn(torch.autograd.Function):
            @staticmethod
            def forward(ctx, b: Tensor, D11: Tensor) -> Tensor:  # type: ignore[override]
                w = _forward_kernel(b, D11)
                ctx.save_for_backward(w, D11)
                return w

            @staticmethod
            def backward(ctx, g_w: Tensor) -> tuple[Tensor, Tensor]:  # type: ignore[override]
                w, D11 = ctx.saved_tensors
                g_v = _backward_kernel(w, g_w, D11)
                return g_v, torch.tril(g_v @ w.T, -1)

        self._fn = _Fn

    def __call__(self, b: Tensor, D11: Tensor) -> Tensor:
        """``b`` (q, batch), ``D11`` (q, q) -> ``w`` (q, batch)."""
        return self._fn.apply(b, D11)


def ren_pre(m: RenMatrices, x: Tensor, u: Tensor) -> Tensor:
    """(q, batch) pre-activations ``Lambda^-1 (C1 x + D12 u)``; ``x`` (n, batch), ``u`` (m, batch)."""
    return m.pre @ torch.cat([x, u], dim=0)


def ren_post(m: RenMatrices, x: Tensor, w: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
    """``(x_next (n, batch), y (p, batch))`` from the state, the neurons and the input at t."""
    out = m.post @ torch.cat([x, w, u], dim=0)
    p = m.post.shape[0] - x.shape[0]
    return out[p:], out[:p]


def ren_step(m: RenMatrices, x: Tensor, u: Tensor, equilibrium: Equilibrium) -> tuple[Tensor, Tensor]:
    """One REN step, feature-major: ``(x (n, batch), u (m, batch)) -> (x_next (n, batch), y (p, batch))``."""
    return ren_post(m, x, equilibrium(ren_pre(m, x, u), m.D11), u)
