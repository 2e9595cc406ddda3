"""PETS (Chua et al. 2018): probabilistic ensemble + trajectory sampling, context-unaware.

The ensemble is the whole model: pre-trained in T_pre like CASRL's h, then retrained
on *all* data after every adaptive episode.  It plans with the same constrained CVaR
objective on its own predictions (there is no separate prior model, so no prior
constraint), with TS-inf (``planner.propagation=ts_inf``, one member per particle) or
TS-1 (``ts_1``, members re-drawn every step).
"""

from __future__ import annotations



import numpy as np

from casrl.buffer import Episode, EpisodicReplay
from casrl.methods.model_based import ModelBasedMethod


class PETS(ModelBasedMethod):
    name = "pets"
    checkpointed = ("adapt_data",)
    preset = {"all": {"planner": {"prior_constraint": False}}}

    def __init__(self, cfg, task, device, seed) -> None:
        super().__init__(cfg, task, device, seed)
        self.adapt_data = EpisodicReplay(capacity=100_000)

    def act(self, obs: np.ndarray, phase: str) -> np.ndarray:
        if phase == "pretrain":
            return self.pretrain_act(obs)
        return self.plan(obs, self.h_step(), with_prior=False)

    def end_episode(self, episode: Episode, phase: str) -> dict[str, float]:
        if phase == "pretrain":
            return self.end_pretrain_episode(episode)
        if phase == "eval":
            return {}
        self.adapt_data.add(episode)
        return self.fit_h_on(self.pretrain_data.episodes + self.adapt_data.episodes)

    def prediction_errors(self, episode: Episode) -> tuple[float, float]:
        return self.h_prediction_errors(episode)
