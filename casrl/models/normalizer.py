"""Per-dimension standardisation kept inside the model's state dict.

Models learn in standardised units so one learning rate and one sigma floor suit every
state dimension (cart position in metres, angular velocity in rad/s, ...).  The
statistics are buffers, so checkpoints carry them and a resumed run is bit-identical.
"""

from __future__ import annotations

import torch
from torch import nn


class Normalizer(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6, std_floor: float | None = None) -> None:
        """``std_floor`` (raw units): the least std a dimension is scaled by.  A dimension that
        barely moves in the data it is fitted on (the patient's head in T_pre) would otherwise
        turn a later, ordinary movement into hundreds of sigmas."""
        super().__init__()
        self.eps = eps
        self.std_floor = std_floor
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    @torch.no_grad()
    def fit(self, data: torch.Tensor) -> None:
        data = data.reshape(-1, data.shape[-1]).float()
        if data.shape[0] == 0:
            return
        self.mean.copy_(data.mean(0))
        std = data.std(0, unbiased=False) if data.shape[0] > 1 else torch.ones_like(self.mean)
        if self.std_floor is not None:  # the floor is the scale of a dimension that did not move, constant ones included
            self.std.copy_(std.clamp_min(self.std_floor))
        else:
            self.std.copy_(torch.where(std < self.eps, torch.ones_like(std), std))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.std + self.mean
