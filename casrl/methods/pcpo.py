"""PCPO (Yang et al. 2020): the model-free constrained policy-optimisation baseline.

A Gaussian MLP policy on ``task.features(s)``, a reward and a cost value network,
GAE for both, and every ``episodes_per_update`` adaptive episodes one PCPO update
(:mod:`casrl.methods.pcpo_update`): a TRPO step on the reward advantage, its
projection onto the linearised cost constraint, a backtracking line search, then
value regression.

How it fits the shared run loop, and why:

* **No pre-training phase** (``pretrains = False``).  PCPO has no model, so T_pre has
  nothing to pre-train that T_adapt does not train too; its "pre-training" would be
  PCPO on the nominal system, which we fold into its (much larger) adaptive budget.
  Adaptive episodes draw disturbances from T_adapt as for every method, so the
  policy learns to be robust over the distribution (it has no context input).
* **Budget.**  The ``paper`` preset gives PCPO 2000 adaptive episodes (400k steps on
  cart-pole, 100 updates of 20 episodes) against 100 for the model-based methods; the
  paper only reports its converged value.  ``smoke`` keeps it tiny.
* **Reward.**  The run loop hands methods transitions, not rewards, so PCPO learns from
  ``task.reward`` on the observed transitions, the very reward the planners score
  (on cart-pole it uses the nominal pole length); the env's own reward is what the
  loop reports, as for every method.  Cost = 1 on an unsafe transition.
* **Constraint units.**  The limit ``cost_limit`` is on the expected undiscounted
  episode cost.  The cost surrogate is the per-step mean of ``ratio * A_C``, so the
  violation is rescaled to per-step units, ``c = (J_C - d) / T`` (as OmniSafe does).
  Cost advantages are centred but not rescaled, so ``b`` keeps those units; reward
  advantages are standardised (the TRPO step's length does not depend on g's scale).
* **Line search** (OmniSafe's acceptance test): KL within 1.5 x max_kl and the cost
  surrogate rising by at most ``max(-c, 0)``; the reward surrogate must not drop only
  while the policy is feasible, so recovery steps from an infeasible policy can be taken.
* **Acting.**  Adaptive episodes sample from the policy; evaluation uses its mean.
  Observations are not normalised (a running normaliser would move the policy between
  updates, outside the trust region).
* ``prediction_errors`` is NaN, NaN: there is no dynamics model.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor

from casrl.buffer import Episode
from casrl.config import Config
from casrl.envs.task import TaskSpec
from casrl.methods.base import Method
from casrl.methods.pcpo_update import gae, line_search, pcpo_step
from casrl.models.policy import GaussianPolicy, ValueNet


class PCPOConfig(BaseModel):
    """``cfg.method`` for ``pcpo`` (unknown keys are an error)."""

    model_config = ConfigDict(extra="forbid")

    hidden: list[int] = Field(default_factory=lambda: [64, 64])
    activation: Literal["tanh", "relu", "silu"] = "tanh"
    init_log_std: float = -0.5
    episodes_per_update: int = Field(10, ge=1, description="adaptive episodes collected per PCPO update")
    cost_limit: float = Field(1.0, ge=0, description="d: allowed expected number of unsafe steps per episode")
    gamma: float = Field(0.99, gt=0, le=1)
    lam: float = Field(0.95, ge=0, le=1)
    cost_gamma: float = Field(0.99, gt=0, le=1)
    cost_lam: float = Field(0.95, ge=0, le=1)
    max_kl: float = Field(0.01, gt=0, description="trust-region radius delta")
    projection: Literal["kl", "l2"] = "kl"
    cg_iters: int = Field(10, ge=1)
    cg_damping: float = Field(0.1, ge=0)
    line_search_steps: int = Field(15, ge=1)
    line_search_decay: float = Field(0.8, gt=0, lt=1)
    kl_tolerance: float = Field(1.5, ge=1)
    vf_lr: float = Field(1e-3, gt=0)
    vf_iters: int = Field(80, ge=0, description="minibatch steps per update for each value network")
    vf_batch: int = Field(256, ge=1)
    deterministic_eval: bool = True


def _flat(tensors: tuple[Tensor, ...]) -> Tensor:
    return torch.cat([t.reshape(-1) for t in tensors])


class PCPO(Method):
    settings_model = PCPOConfig
    name = "pcpo"
    checkpointed = ("policy", "vf", "cf", "value_opt", "batch", "updates")
    pretrains = False
    preset = {
        "smoke": {"adapt_episodes": 8, "method": {"episodes_per_update": 4, "hidden": [32, 32], "vf_iters": 20}},
        "paper": {"adapt_episodes": 2000, "method": {"episodes_per_update": 20}},
    }

    def __init__(self, cfg: Config, task: TaskSpec, device: torch.device, seed: int) -> None:
        super().__init__(cfg, task, device, seed)
        self.pc = pc = PCPOConfig.model_validate(cfg.method)
        torch.manual_seed(seed)  # module initialisation below draws from the global RNG
        in_dim = task.feature_dim
        self.policy = GaussianPolicy(in_dim, task.act_dim, pc.hidden, pc.activation, pc.init_log_std).to(device)
        self.vf = ValueNet(in_dim, pc.hidden, pc.activation).to(device)
        self.cf = ValueNet(in_dim, pc.hidden, pc.activation).to(device)
        self.value_opt = torch.optim.Adam([*self.vf.parameters(), *self.cf.parameters()], lr=pc.vf_lr)
        self.low, self.high = task.action_low.to(device), task.action_high.to(device)
        self.batch: list[dict[str, Tensor]] = []
        self.updates = 0
        self._raw: list[Tensor] = []

    # ---- acting -------------------------------------------------------------------
    def begin_episode(self, phase: str) -> None:
        self._raw = []

    @torch.no_grad()
    def act(self, obs: np.ndarray, phase: str) -> np.ndarray:
        x = self.task.features(torch.as_tensor(obs, dtype=torch.float32).to(self.device))
        mean, log_std = self.policy(x)
        if phase == "eval" and self.pc.deterministic_eval:
            raw = mean
        else:
            noise = torch.randn(mean.shape, generator=self.generator).to(self.device)
            raw = mean + torch.exp(log_std) * noise
            self._raw.append(raw.cpu())
        return torch.maximum(torch.minimum(raw, self.high), self.low).cpu().numpy().astype(np.float32)

    def prediction_errors(self, episode: Episode) -> tuple[float, float]:
        return float("nan"), float("nan")

    # ---- learning -----------------------------------------------------------------
    def end_episode(self, episode: Episode, phase: str) -> dict[str, float]:
        if phase == "eval":
            return {}
        self.batch.append(
            {"obs": episode.obs, "act": episode.act, "raw": torch.stack(self._raw), "next_obs": episode.next_obs,
             "cost": episode.unsafe.float()}
        )
        if len(self.batch) < self.pc.episodes_per_update:
            return {}
        info = self.update(self.batch)
        self.batch = []
        return info

    def update(self, batch: list[dict[str, Tensor]]) -> dict[str, float]:
        pc, dev, pol = self.pc, self.device, self.policy
        xs, raws, adv_r, adv_c, ret_r, ret_c = [], [], [], [], [], []
        with torch.no_grad():
            for ep in batch:
                obs, nxt = ep["obs"].to(dev), ep["next_obs"].to(dev)
                x, x_last = self.task.features(obs), self.task.features(nxt[-1])
                rew = self.task.reward(obs, ep["act"].to(dev), nxt).float()
                a_r, g_r = gae(rew, self.vf(x), self.vf(x_last), pc.gamma, pc.lam)
                a_c, g_c = gae(ep["cost"].to(dev), self.cf(x), self.cf(x_last), pc.cost_gamma, pc.cost_lam)
                xs.append(x), raws.append(ep["raw"].to(dev))
                adv_r.append(a_r), adv_c.append(a_c), ret_r.append(g_r), ret_c.append(g_c)
        X, A = torch.cat(xs), torch.cat(raws)
        Ar, Ac = torch.cat(adv_r), torch.cat(adv_c)
        Ar = (Ar - Ar.mean()) / (Ar.std(unbiased=False) + 1e-8)
        Ac = Ac - Ac.mean()
        ep_cost = float(np.mean([float(ep["cost"].sum()) for ep in batch]))
        ep_len = float(np.mean([ep["cost"].shape[0] for ep in batch]))
        c = (ep_cost - pc.cost_limit) / ep_len

        params = list(pol.parameters())
        with torch.no_grad():
            old_mean, old_log_std = (t.detach() for t in pol(X))
            old_logp = pol.log_prob(X, A)

        def surrogates() -> tuple[Tensor, Tensor]:
            ratio = torch.exp(pol.log_prob(X, A) - old_logp)
            return (ratio * Ar).mean(), (ratio * Ac).mean()

        sur_r, sur_c = surrogates()
        g = _flat(torch.autograd.grad(sur_r, params, retain_graph=True))
        b = _flat(torch.autograd.grad(sur_c, params))

        def fvp(v: Tensor) -> Tensor:
            kl = pol.kl_from(old_mean, old_log_std, X)
            grads = _flat(torch.autograd.grad(kl, params, create_graph=True))
            return _flat(torch.autograd.grad(torch.dot(grads, v), params)) + pc.cg_damping * v

        step = pcpo_step(g, b, c, fvp, pc.max_kl, pc.projection, pc.cg_iters)
        theta0 = torch.nn.utils.parameters_to_vector(params).detach()
        r0, c0 = float(sur_r.detach()), float(sur_c.detach())

        def set_theta(theta: Tensor) -> None:
            with torch.no_grad():
                i = 0
                for p in params:
                    p.copy_(theta[i : i + p.numel()].view_as(p))
                    i += p.numel()

        def evaluate(frac: float) -> tuple[float, float, float]:
            set_theta(theta0 + frac * step.step)
            with torch.no_grad():
                new_r, new_c = surrogates()
                kl = pol.kl_from(old_mean, old_log_std, X)
            return float(new_r) - r0, float(new_c) - c0, float(kl)

        ls = line_search(
            evaluate, max_kl=pc.max_kl, cost_slack=max(-c, 0.0), need_improvement=c <= 0.0,
            steps=pc.line_search_steps, decay=pc.line_search_decay, kl_tolerance=pc.kl_tolerance,
        )
        set_theta(theta0 + ls.frac * step.step)
        vf_loss, cf_loss = self.fit_values(X, torch.cat(ret_r), torch.cat(ret_c))
        self.updates += 1
        return {
            "pcpo_ep_cost": ep_cost,
            "pcpo_violation": c,
            "pcpo_projected": float(step.coef > 0),
            "pcpo_step_frac": ls.frac,
            "pcpo_kl": ls.kl,
            "pcpo_vf_loss": vf_loss,
            "pcpo_cf_loss": cf_loss,
            "pcpo_log_std": float(pol.log_std.detach().mean()),
        }

    def fit_values(self, X: Tensor, ret_r: Tensor, ret_c: Tensor) -> tuple[float, float]:
        vf_loss = cf_loss = float("nan")
        n = X.shape[0]
        for _ in range(self.pc.vf_iters):
            idx = torch.randint(n, (min(self.pc.vf_batch, n),), generator=self.generator).to(self.device)
            lv = ((self.vf(X[idx]) - ret_r[idx]) ** 2).mean()
            lc = ((self.cf(X[idx]) - ret_c[idx]) ** 2).mean()
            loss = lv + lc
            if not torch.isfinite(loss):
                raise FloatingPointError("PCPO value loss is not finite")
            self.value_opt.zero_grad(set_to_none=True)
            loss.backward()
            self.value_opt.step()
            vf_loss, cf_loss = float(lv.detach()), float(lc.detach())
        return vf_loss, cf_loss
