"""M_inf: a bounded multilayer perceptron (paper Section 4: widths 6, 10, 10, 2).

Sigmoid activations after the two hidden layers and ``tanh`` at the output,
so every output component lies in (-1, 1) for every input and every value of
the weights: the bound holds by construction, which is what makes
``u = M_2(.) * M_inf(.)`` an l_2 signal whenever the REN output is.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["BoundedMLP", "mlp_forward"]


class BoundedMLP(nn.Module):
    """``widths[0] -> ... -> widths[-1]``; sigmoid hidden layers, tanh output, |output| < 1.

    Parameters
    ----------
    widths : layer widths, e.g. ``(6, 10, 10, 2)``
    init_std : standard deviation of the initial weights (biases start at 0)
    generator : RNG of the initialisation
    """

    def __init__(self, widths: tuple[int, ...], init_std: float, generator: torch.Generator,
                 dtype: torch.dtype = torch.float64) -> None:
        super().__init__()
        self.widths = tuple(widths)
        self.weights = nn.ParameterList(
            nn.Parameter(init_std * torch.randn(o, i, generator=generator, dtype=dtype))
            for i, o in zip(widths[:-1], widths[1:]))
        self.biases = nn.ParameterList(nn.Parameter(torch.zeros(o, dtype=dtype)) for o in widths[1:])

    def params(self) -> list[tuple[Tensor, Tensor]]:
        """``[(W_k (out, in), b_k (out,))]`` per layer."""
        return list(zip(self.weights, self.biases))

    def forward(self, z: Tensor) -> Tensor:
        """``z (widths[0], batch) -> (widths[-1], batch)``."""
        return mlp_forward(self.params(), z)


def mlp_forward(layers: list[tuple[Tensor, Tensor]], z: Tensor) -> Tensor:
    """Feature-major: ``z (widths[0], batch) -> (widths[-1], batch)`` in (-1, 1)."""
    for k, (W, b) in enumerate(layers):
        z = W @ z + b[:, None]
        z = torch.tanh(z) if k == len(layers) - 1 else torch.sigmoid(z)
    return z
