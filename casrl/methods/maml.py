"""GrBAL-style gradient-based meta-learned dynamics (Nagabandi et al. 2018) as a baseline.

One deterministic MLP predicts the standardised state change from ``features(s) ++ a``.
It is meta-trained with second-order MAML where a task is one episode (one hidden
disturbance): one SGD step on ``M`` consecutive transitions, the meta-loss on the
next ``M``.  At run time the model is re-adapted at every control step from the last
``M`` transitions of the current episode and the same constrained CEM-MPC as CASRL
plans on the adapted parameters.

Choices, and why:

* **No prior constraint.**  MAML has no separate prior model to roll out, so the
  planner's prior-constraint term is off (``with_prior=False``); the learned-model
  constraint, the action constraint, CVaR and lambda are CASRL's.
* **One particle by default** (the ``all`` preset sets ``planner.particles = 1``): the
  model is deterministic, so every particle of a candidate would follow the same
  trajectory and CVaR over them equals the single value.  A larger ``particles``
  override is accepted and gives the same plans at proportionally higher cost.
* **Inner learning rate 0.1**, not the 1e-3 often quoted for GrBAL (its authors' public
  scripts use 0.01).  In standardised units one plain step of 1e-3 barely moves the
  network within our meta-training budget: on cart-pole (40 random-action episodes,
  600 meta-updates, held-out disturbances) the causal one-step error went 0.0616 ->
  0.0613 with 1e-3, 0.0607 -> 0.0572 with 0.01 and 0.0833 -> 0.0398 with 0.1
  (unadapted -> adapted).  ``method.inner_lr`` restores any of them.
* **Normalisers** are refitted on all T_pre data after each pre-training episode
  (as the ensemble does) and then frozen, so meta-training on adaptive episodes never
  changes what the meta-parameters mean.  Without pre-training they are fitted once,
  on the first adaptive episode.
* **Meta-training data**: T_pre episodes during pre-training; afterwards the replay of
  adaptive episodes only ("continue meta-training on the replay").
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from casrl.buffer import Episode, EpisodicReplay
from casrl.config import Config
from casrl.envs.task import TaskSpec
from casrl.methods.base import ContextRecorder, Method, masked_mse
from casrl.models.meta import MetaDynamics, Params, sample_task_windows
from casrl.planning.mpc import NO_STATE_CONSTRAINTS, MPCPlanner
from casrl.planning.rollout import StepFn


class MAMLConfig(BaseModel):
    """``cfg.method`` for ``maml`` (unknown keys are an error)."""

    model_config = ConfigDict(extra="forbid")

    hidden: list[int] = Field(default_factory=lambda: [128, 128], description="the paper's size for all MLPs")
    activation: Literal["silu", "relu", "tanh"] = "silu"
    window: int = Field(16, ge=1, description="M: transitions in the inner step, and in the meta-loss window")
    inner_lr: float = Field(0.1, gt=0, description="plain SGD step size of the inner (adaptation) step")
    outer_lr: float = Field(1e-3, gt=0, description="Adam step size on the meta-parameters")
    meta_batch: int = Field(10, ge=1, description="tasks (episode windows) per meta-update")
    pretrain_updates: int = Field(200, ge=0, description="meta-updates after each T_pre episode")
    updates_per_episode: int = Field(100, ge=0, description="meta-updates after each adaptive episode")
    replay_episodes: int = Field(100, ge=1, description="adaptive episodes kept for meta-training")
    grad_clip: float | None = Field(10.0, gt=0, description="meta-gradient norm clip; None = off")
    eval_chunk: int = Field(64, ge=1, description="vmap chunk over time steps in prediction_errors")


class MAML(ContextRecorder, Method):
    settings_model = MAMLConfig
    name = "maml"
    checkpointed = ("model", "opt", "pretrain_data", "replay", "planner", "pretrain_episodes_done", "trained",
                    "norm_fitted", "meta_updates", "dev_gen")
    preset = {
        "all": {"planner": {"particles": 1}},
        "smoke": {"method": {"hidden": [32, 32], "meta_batch": 4, "pretrain_updates": 20, "updates_per_episode": 10}},
        "paper": {"method": {"hidden": [128, 128], "pretrain_updates": 500, "updates_per_episode": 100}},
    }

    def __init__(self, cfg: Config, task: TaskSpec, device: torch.device, seed: int) -> None:
        super().__init__(cfg, task, device, seed)
        self.mc = MAMLConfig.model_validate(cfg.method)
        torch.manual_seed(seed)  # module initialisation below draws from the global RNG
        self.in_dim = task.feature_dim + task.act_dim
        self.model = MetaDynamics(self.in_dim, task.obs_dim, self.mc.hidden, self.mc.activation).to(device)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=self.mc.outer_lr)
        self.pretrain_data = EpisodicReplay(capacity=10_000)
        self.replay = EpisodicReplay(self.mc.replay_episodes)
        self.dev_gen = self.generator if device.type == "cpu" else torch.Generator(device=device).manual_seed(seed)
        # one deterministic network: every particle of a candidate is the same trajectory, so one row each
        self.planner = MPCPlanner(task, cfg.cem, cfg.planner, self.dev_gen, 1, device, learned_per=1, prior_per=1)
        self.pretrain_episodes_done = 0
        self.trained = False
        self.norm_fitted = False
        self.meta_updates = 0
        self.reset_context()

    # ---- model inputs -------------------------------------------------------------
    def raw_xy(self, obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        obs = obs.to(self.device)
        return torch.cat([self.task.features(obs), act.to(self.device)], -1), next_obs.to(self.device) - obs

    def xy(self, obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Standardised inputs and state-change targets."""
        x, y = self.raw_xy(obs, act, next_obs)
        return self.model.in_norm.normalize(x), self.model.out_norm.normalize(y)

    def fit_normalizers(self, episodes: list[Episode]) -> None:
        obs, act, nxt = (torch.cat([getattr(e, k) for e in episodes]) for k in ("obs", "act", "next_obs"))
        x, y = self.raw_xy(obs, act, nxt)
        self.model.in_norm.fit(x)
        self.model.out_norm.fit(y)
        self.norm_fitted = True

    # ---- adaptation and planning ----------------------------------------------------
    def adapted_params(self) -> Params:
        """One inner step on the current episode's last M transitions (none: the meta-parameters)."""
        params = self.model.detached_params()
        recent = self.recent_context(self.mc.window)
        if recent is None:
            return params
        xn, yn = self.xy(*recent)
        return self.model.adapt(params, xn, yn, None, self.mc.inner_lr)

    def model_step(self, params: Params) -> StepFn:
        """The adapted network as a one-member "ensemble"; a prior row (unused) gets the same model."""
        model = self.model

        def predict(states: torch.Tensor, acts: torch.Tensor) -> torch.Tensor:
            xn = model.in_norm.normalize(torch.cat([self.task.features(states), acts], -1))
            return states + model.out_norm.denormalize(model.apply(params, xn).float())

        def step(learned, prior, act):
            return predict(learned, act), (predict(prior, act) if prior is not None else None)

        return step

    def begin_episode(self, phase: str) -> None:
        self.planner.reset()
        self.reset_context()

    def act(self, obs: np.ndarray, phase: str) -> np.ndarray:
        if phase == "pretrain" and (self.pretrain_episodes_done < self.cfg.pretrain.random_episodes or not self.trained):
            return self.random_action()
        with torch.no_grad():
            step = self.model_step(self.adapted_params())
        # T_pre is not safety-critical: no state constraint there
        constraints = NO_STATE_CONSTRAINTS if phase == "pretrain" else None
        action = self.planner.plan(torch.as_tensor(obs), step, with_prior=False, constraints=constraints)
        return action.cpu().numpy().astype(np.float32)

    # ---- learning -----------------------------------------------------------------
    def meta_train(self, episodes: list[Episode], updates: int) -> dict[str, float]:
        if not episodes or updates == 0:
            return {}
        with torch.no_grad():
            tasks = [self.xy(e.obs, e.act, e.next_obs) for e in episodes]
        loss = plain = None
        for _ in range(updates):
            batch = sample_task_windows(tasks, self.mc.window, self.mc.meta_batch, self.generator)
            if batch is None:
                return {}
            loss, plain = self.model.meta_loss(self.model.params(), *batch, self.mc.inner_lr)
            if not torch.isfinite(loss):
                raise FloatingPointError("MAML meta-loss is not finite")
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            if self.mc.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.mc.grad_clip)
            self.opt.step()
            self.meta_updates += 1
        self.trained = True
        return {"maml_meta_loss": float(loss.detach()), "maml_unadapted_loss": float(plain)}

    def end_episode(self, episode: Episode, phase: str) -> dict[str, float]:
        if phase == "eval":
            return {}
        if phase == "pretrain":
            self.pretrain_data.add(episode)
            self.pretrain_episodes_done += 1
            self.fit_normalizers(self.pretrain_data.episodes)
            return self.meta_train(self.pretrain_data.episodes, self.mc.pretrain_updates)
        if not self.norm_fitted:
            self.fit_normalizers([episode])
        self.replay.add(episode)
        return self.meta_train(self.replay.episodes, self.mc.updates_per_episode)

    @torch.no_grad()
    def prediction_errors(self, episode: Episode) -> tuple[float, float]:
        """Causal: transition t is predicted by the model adapted on transitions [t-M, t)."""
        if not self.trained:
            return float("nan"), float("nan")
        T, n = len(episode), self.mc.window
        xn, yn = self.xy(episode.obs, episode.act, episode.next_obs)
        idx = torch.arange(T, device=self.device)[:, None] - n + torch.arange(n, device=self.device)[None, :]
        mask = idx >= 0
        idx = idx.clamp_min(0)
        theta = self.model.detached_params()
        batched = self.model.adapt_many(theta, xn[idx], yn[idx], mask, self.mc.inner_lr, self.mc.eval_chunk)
        delta = self.model.out_norm.denormalize(self.model.apply_many(batched, xn[:, None])[:, 0])
        pred = episode.obs + delta.cpu()
        return masked_mse(pred, episode.next_obs, episode.unsafe)


class MAMLNoPretrain(MAML):
    """Ablation (paper Fig. 6, "CASRL and MAML with and without the pre-training phase").

    The meta-parameters start from their random initialisation and are meta-trained only on
    the replay of adaptive episodes.  The normalisers are fitted once, on the first adaptive
    episode, as casrl-no-pretrain's are, so the two ablations lose the same thing.  Until that
    first episode ends the planner plans on the untrained network.
    The paper's "pre-training matters, especially for CASRL" compares CASRL's gain from
    pre-training with this method's (``service.results.claims``, C4).
    """

    name = "maml-no-pretrain"
    pretrains = False
