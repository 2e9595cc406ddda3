"""Gaussian MLP policy and value networks for the model-free PCPO baseline.

The policy's log standard deviation is a free parameter, not a function of the state
(the usual TRPO/PCPO choice): exploration then changes only through the trust-region
step itself, and the KL between two policies has a closed form, which keeps the
Fisher-vector products exact.  Actions are the raw Gaussian samples; clipping to the
action box happens outside, so log-probabilities stay those of the sampled value.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from casrl.models.mlp import mlp as plain_mlp

__all__ = ["GaussianPolicy", "ValueNet", "mlp"]



def mlp(
    in_dim: int, out_dim: int, hidden: Sequence[int], activation: str = "tanh", out_scale: float = 1.0
) -> nn.Sequential:
    """An MLP whose last layer is scaled by ``out_scale`` (0.01 gives a near-zero initial policy mean)."""
    layers = list(plain_mlp(in_dim, out_dim, hidden, activation))
    last = layers[-1]
    assert isinstance(last, nn.Linear)
    with torch.no_grad():
        last.weight.mul_(out_scale)
        last.bias.zero_()
    return nn.Sequential(*layers)


class GaussianPolicy(nn.Module):
    def __init__(
        self,
        in_dim: int,
        act_dim: int,
        hidden: Sequence[int] = (64, 64),
        activation: str = "tanh",
        init_log_std: float = -0.5,
    ) -> None:
        super().__init__()
        self.mean_net = mlp(in_dim, act_dim, hidden, activation, out_scale=0.01)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Mean ``(..., A)`` and log-std broadcast to the same shape."""
        mean = self.mean_net(x)
        return mean, self.log_std.expand_as(mean)

    def log_prob(self, x: Tensor, act: Tensor) -> Tensor:
        mean, log_std = self(x)
        z = (act - mean) * torch.exp(-log_std)
        return (-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)

    def kl_from(self, old_mean: Tensor, old_log_std: Tensor, x: Tensor) -> Tensor:
        """Mean over rows of KL(old || self), in closed form for diagonal Gaussians."""
        mean, log_std = self(x)
        var, old_var = torch.exp(2 * log_std), torch.exp(2 * old_log_std)
        kl = log_std - old_log_std + (old_var + (old_mean - mean) ** 2) / (2 * var) - 0.5
        return kl.sum(-1).mean()


class ValueNet(nn.Module):
    def __init__(self, in_dim: int, hidden: Sequence[int] = (64, 64), activation: str = "tanh") -> None:
        super().__init__()
        self.net = mlp(in_dim, 1, hidden, activation)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x).squeeze(-1)
