"""Shared machinery of the model-based methods: the ensemble h, pre-training, planning.

CASRL, its ablations and PETS all learn a probabilistic ensemble on T_pre data
(random, then unconstrained MPC episodes so the data also covers unsafe states) and
plan with the same constrained CEM; they differ in the step function they roll out and
in what they learn after each episode.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from casrl.buffer import Episode, EpisodicReplay
from casrl.config import Config
from casrl.envs.task import TaskSpec
from casrl.methods.base import ContextRecorder, Method, masked_mse
from casrl.models.ensemble import GaussianEnsemble, PlanningEnsemble
from casrl.planning.mpc import MPCPlanner
from casrl.planning.rollout import JointStep, StepFn


class ModelBasedMethod(ContextRecorder, Method):
    def __init__(self, cfg: Config, task: TaskSpec, device: torch.device, seed: int) -> None:
        super().__init__(cfg, task, device, seed)
        torch.manual_seed(seed)  # module initialisation below draws from the global RNG
        ec = cfg.ensemble
        self.in_dim = task.feature_dim + task.act_dim
        self.h = GaussianEnsemble(self.in_dim, task.obs_dim, ec.members, ec.hidden).to(device)
        self.h_opt = torch.optim.Adam(self.h.parameters(), lr=ec.lr, weight_decay=ec.weight_decay)
        self.pretrain_data = EpisodicReplay(capacity=10_000)
        # random draws on the hot path come from a generator on the model's device
        self.dev_gen = self.generator if device.type == "cpu" else torch.Generator(device=device).manual_seed(seed)
        self.planner = MPCPlanner(task, cfg.cem, cfg.planner, self.dev_gen, ec.members, device)
        self.pretrain_episodes_done = 0
        self.h_trained = False
        self.reset_context()

    # ---- model inputs -------------------------------------------------------------
    def model_input(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.task.features(obs), act], -1)

    def h_mean_next(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Ensemble-mean prediction of the next state (raw units)."""
        if not self.h_trained:  # no prior knowledge: "nothing changes" (casrl-no-pretrain)
            return obs.to(self.device)
        mean, _ = self.h.predict(self.model_input(obs, act).to(self.device))
        return obs.to(self.device) + mean.mean(0)

    def ensemble_step(
        self, states: torch.Tensor, acts: torch.Tensor, view: PlanningEnsemble | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Sample ``s' = s + delta`` from every member's Gaussian for ``(E, N, .)`` rows.

        Returns the next states and the standardised inputs (CASRL's g reuses them).
        ``view`` (a :meth:`GaussianEnsemble.planning_view` built once per control step)
        runs the networks in the planner's compute dtype without per-op casts.
        """
        xn = self.h.in_norm.normalize(self.model_input(states, acts))
        if not self.h_trained:
            return states, xn
        mean, logvar = (view or self.h.forward_normalized)(xn)
        eps = torch.randn(mean.shape, generator=self.dev_gen, device=mean.device)
        # mean + exp(logvar / 2) * eps, de-standardised: the same ops in the same order as
        # out_norm.denormalize(mean + exp(0.5 * logvar) * eps), in place on one temporary
        delta = logvar.mul(0.5).exp_().mul_(eps).add_(mean)
        delta = delta.mul_(self.h.out_norm.std).add_(self.h.out_norm.mean)
        return states + delta, xn

    def h_step(self) -> StepFn:
        """The ensemble alone, on learned and prior rows together (:class:`JointStep`)."""
        view = self.h.planning_view(self.planner.compute_dtype) if self.h_trained else None

        def step(both: torch.Tensor, act: torch.Tensor, m: int) -> torch.Tensor:
            return self.ensemble_step(both, act, view)[0]

        return JointStep(step)

    # ---- acting -------------------------------------------------------------------
    def begin_episode(self, phase: str) -> None:
        self.planner.reset()
        self.reset_context()

    def pretrain_act(self, obs: np.ndarray) -> np.ndarray:
        """Random episodes first, then MPC on h with every constraint off (T_pre is not safety-critical)."""
        if self.pretrain_episodes_done < self.cfg.pretrain.random_episodes or not self.h_trained:
            return self.random_action()
        return self.plan(obs, self.h_step(), with_prior=False, constrained=False)

    def plan(self, obs: np.ndarray, step: StepFn, with_prior: bool, constrained: bool = True) -> np.ndarray:
        pc = self.planner.cfg
        saved = (pc.learned_constraint, pc.prior_constraint)
        if not constrained:
            pc.learned_constraint = pc.prior_constraint = False
        try:
            action = self.planner.plan(torch.as_tensor(obs), step, with_prior)
        finally:
            pc.learned_constraint, pc.prior_constraint = saved
        return action.cpu().numpy().astype(np.float32)

    # ---- learning -----------------------------------------------------------------
    def fit_h(self, replay: EpisodicReplay) -> dict[str, float]:
        obs, act, nxt, _ = replay.transitions()
        x = self.model_input(obs, act).to(self.device)
        y = (nxt - obs).to(self.device)
        ec = self.cfg.ensemble
        rep = self.h.fit(x, y, self.h_opt, ec.epochs, ec.batch_size, ec.holdout, self.generator, ec.max_grad_steps)
        self.h_trained = True
        return {"h_train_nll": rep.train_nll, "h_holdout_nll": rep.holdout_nll, "h_holdout_mse": rep.holdout_mse}

    def end_pretrain_episode(self, episode: Episode) -> dict[str, float]:
        self.pretrain_data.add(episode)
        self.pretrain_episodes_done += 1
        return self.fit_h(self.pretrain_data)

    @torch.no_grad()
    def h_prediction_errors(self, episode: Episode) -> tuple[float, float]:
        if not self.h_trained:
            return float("nan"), float("nan")
        pred = self.h_mean_next(episode.obs, episode.act).cpu()
        return masked_mse(pred, episode.next_obs, episode.unsafe)

    # ---- checkpoints --------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            **super().state_dict(),
            "h": self.h.state_dict(),
            "h_opt": self.h_opt.state_dict(),
            "pretrain_data": self.pretrain_data.state_dict(),
            "planner": self.planner.state_dict(),
            "pretrain_episodes_done": self.pretrain_episodes_done,
            "h_trained": self.h_trained,
            "dev_gen": self.dev_gen.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.h.load_state_dict(state["h"])
        self.h_opt.load_state_dict(state["h_opt"])
        self.pretrain_data.load_state_dict(state["pretrain_data"])
        self.planner.load_state_dict(state["planner"])
        self.pretrain_episodes_done = state["pretrain_episodes_done"]
        self.h_trained = state["h_trained"]
        self.dev_gen.set_state(state["dev_gen"])
