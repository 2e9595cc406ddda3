"""Probabilistic ensemble of Gaussian MLPs (Chua et al. 2018): the prior model h and PETS.

Members are stacked into ``(E, in, out)`` weight tensors so the whole ensemble is one
``baddbmm`` per layer: the planner pushes ``E x rows`` through it without a Python loop
over members.  Each member predicts a diagonal Gaussian over the *standardised state
change*; bootstrapped minibatches give the members their diversity (epistemic
uncertainty), the predicted variance carries the aleatoric part.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from casrl.models.normalizer import Normalizer


class EnsembleLinear(nn.Module):
    def __init__(self, members: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_dim)
        self.weight = nn.Parameter(torch.empty(members, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.zeros(members, 1, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


@dataclass
class FitReport:
    train_nll: float
    holdout_nll: float
    holdout_mse: float
    epochs: int


def gaussian_nll(mean: torch.Tensor, logvar: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-element Gaussian negative log-likelihood, constant included."""
    return 0.5 * (logvar + (target - mean) ** 2 * torch.exp(-logvar) + math.log(2 * math.pi))


class GaussianEnsemble(nn.Module):
    """``E`` Gaussian MLPs mapping model inputs to a Gaussian over targets.

    Inputs and targets are raw (unnormalised) tensors at the public methods; the
    planner's hot path uses :meth:`forward_normalized` to skip re-checking shapes.
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        members: int = 5,
        hidden: Sequence[int] = (200, 200, 200),
        activation: str = "silu",
    ) -> None:
        super().__init__()
        self.in_dim, self.out_dim, self.members = in_dim, out_dim, members
        dims = [in_dim, *hidden]
        self.layers = nn.ModuleList(EnsembleLinear(members, a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.head = EnsembleLinear(members, dims[-1], 2 * out_dim)
        self.act = {"silu": F.silu, "relu": F.relu, "tanh": torch.tanh}[activation]
        # soft log-variance bounds (PETS): learned, keep predicted variances in a sane range
        self.max_logvar = nn.Parameter(torch.full((out_dim,), 0.5))
        self.min_logvar = nn.Parameter(torch.full((out_dim,), -10.0))
        self.in_norm = Normalizer(in_dim)
        self.out_norm = Normalizer(out_dim)

    # ---- forward -----------------------------------------------------------------
    def forward_normalized(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x``: ``(E, N, in)`` standardised -> standardised mean and log-variance."""
        h = x
        for layer in self.layers:
            h = self.act(layer(h))
        out = self.head(h).float()
        mean, logvar = out[..., : self.out_dim], out[..., self.out_dim :]
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar

    def predict(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw ``(E, N, in)`` (or ``(N, in)``, shared by all members) -> raw mean, variance."""
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.members, -1, -1)
        mean, logvar = self.forward_normalized(self.in_norm.normalize(x))
        return self.out_norm.denormalize(mean), torch.exp(logvar) * self.out_norm.std**2

    # ---- training ----------------------------------------------------------------
    def fit(
        self,
        inputs: torch.Tensor,
        targets: torch.Tensor,
        optimizer: torch.optim.Optimizer,
        epochs: int,
        batch_size: int = 256,
        holdout_ratio: float = 0.1,
        generator: torch.Generator | None = None,
        max_grad_steps: int | None = None,
    ) -> FitReport:
        """Bootstrapped Gaussian-NLL training on all data so far.

        Normalisers are refitted on the training split each call (the data grows), and
        a held-out split reports generalisation, which tests and logs use.
        """
        n = inputs.shape[0]
        perm = torch.randperm(n, generator=generator)
        n_hold = int(n * holdout_ratio) if n >= 20 else 0
        hold, train = perm[:n_hold], perm[n_hold:]
        x_tr, y_tr = inputs[train], targets[train]
        self.in_norm.fit(x_tr)
        self.out_norm.fit(y_tr)
        xn, yn = self.in_norm.normalize(x_tr), self.out_norm.normalize(y_tr)
        n_tr = xn.shape[0]
        # one bootstrap resample per member, fixed for this fit call
        boot = torch.randint(n_tr, (self.members, n_tr), generator=generator)
        steps, last = 0, float("nan")
        for _ in range(epochs):
            order = boot[:, torch.randperm(n_tr, generator=generator)]
            for start in range(0, n_tr, batch_size):
                idx = order[:, start : start + batch_size]
                mean, logvar = self.forward_normalized(xn[idx])
                loss = gaussian_nll(mean, logvar, yn[idx]).mean()
                loss = loss + 0.01 * (self.max_logvar.sum() - self.min_logvar.sum()) / self.out_dim
                if not torch.isfinite(loss):
                    raise FloatingPointError("ensemble loss is not finite")
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                last = float(loss.detach())
                steps += 1
                if max_grad_steps is not None and steps >= max_grad_steps:
                    break
            if max_grad_steps is not None and steps >= max_grad_steps:
                break
        hold_nll, hold_mse = self.evaluate(inputs[hold], targets[hold]) if n_hold else (float("nan"),) * 2
        return FitReport(train_nll=last, holdout_nll=hold_nll, holdout_mse=hold_mse, epochs=epochs)

    @torch.no_grad()
    def evaluate(self, inputs: torch.Tensor, targets: torch.Tensor) -> tuple[float, float]:
        """Mean per-dimension NLL (standardised units) and MSE (raw units) of the ensemble mean."""
        if inputs.shape[0] == 0:
            return float("nan"), float("nan")
        xn = self.in_norm.normalize(inputs).unsqueeze(0).expand(self.members, -1, -1)
        mean, logvar = self.forward_normalized(xn)
        yn = self.out_norm.normalize(targets)
        nll = gaussian_nll(mean, logvar, yn.unsqueeze(0)).mean().item()
        mse = ((self.out_norm.denormalize(mean.mean(0)) - targets) ** 2).mean().item()
        return nll, mse
