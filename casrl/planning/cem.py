"""Cross-entropy method over action sequences, with truncated-normal sampling and warm start.

The optimiser knows nothing about models: it asks a ``score`` callable for one value per
candidate (the CVaR of the augmented return) and keeps the best sequence it has seen,
because the paper executes the first action of the most preferred sequence.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from pydantic import BaseModel, ConfigDict, Field


class CEMConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    population: int = Field(500, ge=2)
    elites: int = Field(50, ge=1)
    iterations: int = Field(5, ge=1)
    smoothing: float = Field(0.1, ge=0.0, lt=1.0, description="weight of the previous mean/variance")
    truncation: float = Field(2.0, gt=0.0, description="samples truncated at this many sigmas")
    init_var_scale: float = Field(1 / 16, gt=0.0, description="initial variance = scale * (high - low)^2")
    warm_start: bool = True
    clip_variance_to_bounds: bool = Field(
        True, description="shrink the variance so truncated samples stay inside the action box"
    )


class CEM:
    def __init__(
        self,
        cfg: CEMConfig,
        low: torch.Tensor,
        high: torch.Tensor,
        horizon: int,
        generator: torch.Generator,
    ) -> None:
        if cfg.elites > cfg.population:
            raise ValueError("cem.elites must not exceed cem.population")
        self.cfg, self.horizon, self.generator = cfg, horizon, generator
        self.low, self.high = low.float(), high.float()
        self.init_var = cfg.init_var_scale * (self.high - self.low) ** 2
        self._warm: torch.Tensor | None = None

    def reset(self) -> None:
        """New episode: forget the warm start."""
        self._warm = None

    def _initial_mean(self) -> torch.Tensor:
        centre = ((self.low + self.high) / 2).expand(self.horizon, -1).clone()
        if self.cfg.warm_start and self._warm is not None:
            centre[:-1] = self._warm[1:]
        return centre

    def optimize(self, score: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
        """Return the best ``(horizon, act_dim)`` sequence found."""
        cfg = self.cfg
        mean = self._initial_mean()
        var = self.init_var.expand_as(mean).clone()
        best_seq, best_val = mean, -float("inf")
        a = cfg.truncation
        for _ in range(cfg.iterations):
            if cfg.clip_variance_to_bounds:
                room = torch.minimum(mean - self.low, self.high - mean).clamp_min(0.0)
                var = torch.minimum(var, (room / a) ** 2)
            noise = torch.empty((cfg.population, *mean.shape), device=mean.device)
            torch.nn.init.trunc_normal_(noise, 0.0, 1.0, -a, a, generator=self.generator)
            samples = mean + var.sqrt() * noise
            values = score(samples)
            top_val, top_idx = torch.topk(values, cfg.elites)
            if float(top_val[0]) > best_val:
                best_val, best_seq = float(top_val[0]), samples[top_idx[0]].clone()
            elites = samples[top_idx]
            mean = cfg.smoothing * mean + (1 - cfg.smoothing) * elites.mean(0)
            var = cfg.smoothing * var + (1 - cfg.smoothing) * elites.var(0, unbiased=False)
        self._warm = best_seq
        self.last_value = best_val
        return best_seq

    def state_dict(self) -> dict:
        return {"warm": self._warm}

    def load_state_dict(self, state: dict) -> None:
        self._warm = state["warm"]
