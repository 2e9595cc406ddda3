"""Shared machinery of the model-based methods: the ensemble h, pre-training, planning.

CASRL, its ablations and PETS all learn a probabilistic ensemble on T_pre data
(random, then unconstrained MPC episodes so the data also covers unsafe states) and
plan with the same constrained CEM; they differ in the step function they roll out and
in what they learn after each episode.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any, ClassVar

import numpy as np
import torch

from casrl.buffer import Episode, EpisodicReplay
from casrl.config import Config
from casrl.envs.task import TaskSpec
from casrl.methods.base import ContextRecorder, LockstepCell, Method, masked_mse
from casrl.models.ensemble import GaussianEnsemble, PlanningEnsemble
from casrl.planning.mpc import LEARNED_ONLY, NO_STATE_CONSTRAINTS, Constraints, MPCPlanner
from casrl.planning.rollout import JointStep, ParticleLayout, StepFn, start_rows


class ModelBasedMethod(ContextRecorder, Method):
    checkpointed = ("h", "h_opt", "pretrain_data", "planner", "pretrain_episodes_done", "h_trained", "dev_gen")
    #: every model-based method pre-trains h the same way (``pretrain_act``, ``end_pretrain_episode``)
    pretrain_shared = ("generator", "np_rng", "dev_gen", "h", "h_opt", "pretrain_data", "planner",
                       "pretrain_episodes_done", "h_trained")
    #: True when every learned particle carries its own latent draw (CASRL's z): its rows never dedupe
    learned_latent: ClassVar[bool] = False
    lockstep = True

    @classmethod
    def validate_config(cls, cfg: Config) -> None:
        super().validate_config(cfg)
        pc = cfg.planner
        if cfg.eval.lockstep and (pc.propagation == "ts_1" or "sampled" in (pc.learned_propagation, pc.prior_propagation)):
            raise ValueError(
                "eval.lockstep needs rollouts whose only random draws are the latents and the CEM's, made per cell: "
                "set planner.learned_propagation and planner.prior_propagation to member_mean or ensemble_mean and "
                "planner.propagation to ts_inf, or leave eval.lockstep off"
            )
        if cfg.planner.particles % cfg.ensemble.members:
            raise ValueError(
                f"planner.particles ({cfg.planner.particles}) must be a multiple of ensemble.members ({cfg.ensemble.members})"
            )

    def __init__(self, cfg: Config, task: TaskSpec, device: torch.device, seed: int) -> None:
        super().__init__(cfg, task, device, seed)
        torch.manual_seed(seed)  # module initialisation below draws from the global RNG
        ec = cfg.ensemble
        self.in_dim = task.feature_dim + task.act_dim
        self.h = GaussianEnsemble(
            self.in_dim, task.obs_dim, ec.members, ec.hidden,
            input_std_floor=ec.input_std_floor, delta_std_floor=ec.delta_std_floor,
        ).to(device)
        self.h_opt = torch.optim.Adam(self.h.parameters(), lr=ec.lr, weight_decay=ec.weight_decay)
        self.pretrain_data = EpisodicReplay(capacity=10_000)
        # random draws on the hot path come from a generator on the model's device
        self.dev_gen = self.generator if device.type == "cpu" else torch.Generator(device=device).manual_seed(seed)
        pc = cfg.planner
        per = pc.particles // ec.members
        self.planner = MPCPlanner(
            task, cfg.cem, pc, self.dev_gen, ec.members, device,
            learned_per=pc.distinct_per(pc.learned_propagation, per, latent=self.learned_latent),
            prior_per=pc.distinct_per(pc.prior_propagation, per),
        )
        self.pretrain_episodes_done = 0
        self.h_trained = False
        self.reset_context()

    def pretrain_signature(self) -> dict[str, Any] | None:
        """Everything that decides h's pre-training: its settings, the planner's (less what a rollout
        without a prior block never reads) and the planner's row layout, which sets the batch shapes
        and so the float reduction order of its MPC episodes."""
        from casrl.pretrain_cache import ENSEMBLE_FIELDS_UNUSED_IN_PRETRAINING, PLANNER_FIELDS_UNUSED_IN_PRETRAINING

        cfg = self.cfg
        return {
            "env_config": cfg.env.model_dump(mode="json"),
            "pretrain": cfg.pretrain.model_dump(mode="json"),
            "ensemble": cfg.ensemble.model_dump(mode="json", exclude=set(ENSEMBLE_FIELDS_UNUSED_IN_PRETRAINING)),
            "cem": cfg.cem.model_dump(mode="json"),
            "planner": cfg.planner.model_dump(mode="json", exclude=set(PLANNER_FIELDS_UNUSED_IN_PRETRAINING)),
            "learned_per": self.planner.layout.learned_per,
            "compute_dtype": str(self.planner.compute_dtype),
            "device": self.device.type,
        }

    # ---- model inputs -------------------------------------------------------------
    def model_input(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.task.model_input(obs, act)

    def h_mean_next(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Ensemble-mean prediction of the next state (raw units)."""
        if not self.h_trained:  # no prior knowledge: "nothing changes" (casrl-no-pretrain)
            return obs.to(self.device)
        mean, _ = self.h.predict(self.model_input(obs, act).to(self.device))
        return obs.to(self.device) + mean.mean(0)

    def ensemble_step(
        self,
        states: torch.Tensor,
        acts: torch.Tensor,
        view: PlanningEnsemble | None = None,
        learned_rows: int | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Propagate ``s' = s + delta`` through every member for ``(E, N, .)`` rows.

        Rows ``[0, learned_rows)`` form the learned block and the rest the prior block
        (all rows are learned when ``learned_rows`` is None); each block is propagated
        as ``planner.learned_propagation`` / ``prior_propagation`` say.  Returns the next
        states and the standardised inputs (CASRL's g reuses them).  ``view`` (a
        :meth:`GaussianEnsemble.planning_view` built once per control step) runs the
        networks in the planner's compute dtype without per-op casts.
        """
        xn = self.h.in_norm.normalize(self.model_input(states, acts))
        if not self.h_trained:
            return states, xn
        if view is not None and view.deltas_only:
            return states + self.combine_deltas(view.deltas(xn), learned_rows), xn
        mean, logvar = (view or self.h.forward_normalized)(xn)
        return states + self.propagate(mean, logvar, learned_rows), xn

    def planning_view(self) -> PlanningEnsemble | None:
        """h's snapshot for one control step (None while h is untrained).

        When no rollout block samples h's noise, the snapshot keeps only the mean head with
        the de-standardisation folded in: no log-variance, no bounds, no noise per step.
        """
        if not self.h_trained:
            return None
        pc = self.cfg.planner
        sampled = "sampled" in (pc.learned_propagation, pc.prior_propagation)
        return self.h.planning_view(self.planner.compute_dtype, deltas_only=not sampled)

    def blocks(self, n: int, learned_rows: int | None) -> list[tuple[int, int, str, int]]:
        """The row blocks of ``n`` rows as ``(start, stop, propagation, particles per candidate)``:
        the learned block first, then the prior block when ``learned_rows < n``."""
        pc, layout = self.cfg.planner, self.planner.layout
        m = n if learned_rows is None else learned_rows
        blocks = [(0, m, pc.learned_propagation, layout.learned_per)]
        if m < n:
            blocks.append((m, n, pc.prior_propagation, layout.prior_per))
        return blocks

    def combine_deltas(self, delta: torch.Tensor, learned_rows: int | None) -> torch.Tensor:
        """Raw per-member state changes -> each block's propagation (member_mean or ensemble_mean, no noise)."""
        blocks = self.blocks(delta.shape[1], learned_rows)
        if all(mode == "member_mean" for *_, mode, _ in blocks):
            return delta
        parts = [delta[:, a:b].mean(0, keepdim=True).expand(delta.shape[0], b - a, -1) if mode == "ensemble_mean"
                 else delta[:, a:b] for a, b, mode, _ in blocks]
        return parts[0] if len(parts) == 1 else torch.cat(parts, 1)

    def propagate(self, mean: torch.Tensor, logvar: torch.Tensor, learned_rows: int | None) -> torch.Tensor:
        """Standardised member outputs -> raw state changes, block by block (see :meth:`ensemble_step`)."""
        pc = self.cfg.planner
        blocks = self.blocks(mean.shape[1], learned_rows)
        norm = self.h.out_norm
        if all(b[2] == "member_mean" for b in blocks):  # the study preset: no noise, no averaging, no cat
            return mean * norm.std + norm.mean
        if all(b[2] == "sampled" for b in blocks) and not pc.common_random_numbers:
            eps = torch.randn(mean.shape, generator=self.dev_gen, device=mean.device)
            # mean + exp(logvar / 2) * eps, de-standardised: the same ops in the same order as
            # out_norm.denormalize(mean + exp(0.5 * logvar) * eps), in place on one temporary
            delta = logvar.mul(0.5).exp_().mul_(eps).add_(mean)
            return delta.mul_(norm.std).add_(norm.mean)
        parts = []
        for a, b, mode, per in blocks:
            mu = mean[:, a:b]
            if mode == "sampled":
                eps = self.noise_like(mu, per)
                parts.append(logvar[:, a:b].mul(0.5).exp_().mul_(eps).add_(mu))
            elif mode == "ensemble_mean":
                parts.append(mu.mean(0, keepdim=True).expand_as(mu))
            else:
                parts.append(mu)
        delta = parts[0] if len(parts) == 1 else torch.cat(parts, 1)
        return delta * norm.std + norm.mean

    def noise_like(self, x: torch.Tensor, per: int) -> torch.Tensor:
        """Standard normal noise for ``(E, pop * per, D)`` rows; with common random numbers, particle
        ``j`` of member ``e`` draws the same noise for every candidate."""
        if not self.cfg.planner.common_random_numbers:
            return torch.randn(x.shape, generator=self.dev_gen, device=x.device)
        E, n, D = x.shape
        eps = torch.randn(E, 1, per, D, generator=self.dev_gen, device=x.device)
        return eps.expand(E, n // per, per, D).reshape(E, n, D)

    def first_inputs(self, obs0: torch.Tensor, act0: torch.Tensor) -> torch.Tensor:
        """Standardised model inputs of the first horizon step: one row per candidate ``(pop, in)``."""
        return self.h.in_norm.normalize(self.model_input(obs0.expand(act0.shape[0], -1), act0))

    def first_ensemble_step(
        self, obs0: torch.Tensor, x0: torch.Tensor, layout: ParticleLayout, with_prior: bool, view: PlanningEnsemble | None
    ) -> torch.Tensor:
        """The first horizon step: the networks run once per candidate and member, then rows fan out."""
        E, pop = layout.members, x0.shape[0]
        rows = layout.rows + (layout.prior_rows if with_prior else 0)
        pers = [layout.learned_per] + ([layout.prior_per] if with_prior else [])

        def fan(x: torch.Tensor) -> torch.Tensor:  # (E, pop, .) -> every block's rows
            return torch.cat([x.repeat_interleave(k, 1) for k in pers], 1) if len(pers) > 1 else x.repeat_interleave(pers[0], 1)

        if obs0.dim() == 2:  # lockstep: each candidate's own start state, laid out as the rollout's rows
            obs0 = start_rows(obs0, layout, pers)
        if not self.h_trained:
            return obs0.expand(E, rows, -1).clone()

        learned_rows = layout.rows if with_prior else None
        if view is not None and view.deltas_only:
            return obs0 + self.combine_deltas(fan(view.deltas(x0.expand(E, pop, -1))), learned_rows)
        mean, logvar = (view or self.h.forward_normalized)(x0.expand(E, pop, -1))
        return obs0 + self.propagate(fan(mean), fan(logvar), learned_rows)

    def h_step(self) -> StepFn:
        """The ensemble alone, on learned and prior rows together (:class:`JointStep`)."""
        view = self.planning_view()

        def step(both: torch.Tensor, act: torch.Tensor, m: int) -> torch.Tensor:
            return self.ensemble_step(both, act, view, m)[0]

        def first(obs0: torch.Tensor, act0: torch.Tensor, layout: ParticleLayout, with_prior: bool) -> torch.Tensor:
            return self.first_ensemble_step(obs0, self.first_inputs(obs0, act0), layout, with_prior, view)

        return JointStep(step, first if self.cfg.planner.first_step_once else None)

    # ---- acting -------------------------------------------------------------------
    def begin_episode(self, phase: str) -> None:
        self.planner.reset()
        self.reset_context()

    def pretrain_act(self, obs: np.ndarray) -> np.ndarray:
        """Random episodes, then MPC on h: unconstrained (T_pre is not safety-critical, so the data
        cover unsafe states), then with h's own constraint (so they also hold the safe balancing)."""
        pre = self.cfg.pretrain
        done = self.pretrain_episodes_done
        if done < pre.random_episodes or not self.h_trained:
            return self.random_action()
        constraints = NO_STATE_CONSTRAINTS if done < pre.random_episodes + pre.mpc_episodes else LEARNED_ONLY
        return self.plan(obs, self.h_step(), with_prior=False, constraints=constraints)

    # ---- lockstep evaluation -------------------------------------------------------------
    def plans_with_prior(self, transitions_seen: int) -> bool:
        """Whether this control step rolls out h alone for the prior constraint, ``transitions_seen``
        transitions into the episode."""
        return False

    def lockstep_cells(self, seeds: list[int]) -> list[LockstepCell]:
        cells = []
        for seed in seeds:
            cell = self.new_cell(seed, self.planner.low, self.planner.high)
            with self.as_cell(cell):
                self.reset_context()  # the cell's own, fresh context
            cells.append(cell)
        return cells

    def _context_attrs(self) -> dict[str, Any]:
        return {k: v for k, v in vars(self).items() if k.startswith("_ctx_")}

    @contextlib.contextmanager
    def as_cell(self, cell: LockstepCell) -> Iterator[None]:
        """The method's per-episode context is ``cell``'s inside the block (what the block records stays the cell's)."""
        saved = self._context_attrs()
        for k, v in cell.context.items():
            setattr(self, k, v)
        try:
            yield
        finally:
            cell.context = self._context_attrs()
            for k, v in saved.items():
                setattr(self, k, v)

    def observe_cell(self, cell: LockstepCell, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray,
                     unsafe: bool) -> None:
        with self.as_cell(cell):
            self.observe(obs, action, next_obs, unsafe)

    def lockstep_step(self, cells: list[LockstepCell]) -> StepFn:
        """The step that rolls every cell's rows at once; h alone needs nothing per cell."""
        return self.h_step()

    def act_many(self, cells: list[LockstepCell], obs: np.ndarray, phase: str) -> np.ndarray:
        if phase == "pretrain":
            raise ValueError("lockstep is for evaluation episodes")
        seen_by_cell: set[int] = set()
        for cell in cells:
            with self.as_cell(cell):
                seen_by_cell.add(self.transitions_seen())
        if len(seen_by_cell) != 1:  # one prior flag serves every cell's plan only at one step of their episodes
            raise AssertionError(f"lockstep cells are at different steps of their episodes: {sorted(seen_by_cell)}")
        (seen,) = seen_by_cell
        with torch.no_grad():
            step = self.lockstep_step(cells)
        actions = self.planner.plan_many(torch.as_tensor(np.asarray(obs)), step, self.plans_with_prior(seen),
                                         [c.cem for c in cells])
        return actions.cpu().numpy().astype(np.float32)

    def plan(
        self, obs: np.ndarray, step: StepFn, with_prior: bool, constraints: Constraints | None = None
    ) -> np.ndarray:
        action = self.planner.plan(torch.as_tensor(obs), step, with_prior, constraints)
        return action.cpu().numpy().astype(np.float32)

    # ---- learning -----------------------------------------------------------------
    def fit_h(self, replay: EpisodicReplay) -> dict[str, float]:
        obs, act, nxt, _ = replay.transitions()
        x = self.model_input(obs, act).to(self.device)
        y = (nxt - obs).to(self.device)
        ec = self.cfg.ensemble
        rep = self.h.fit(
            x, y, self.h_opt, ec.epochs, ec.batch_size, ec.holdout, self.generator, ec.max_grad_steps, ec.patience,
            fixed_split=ec.holdout_split == "fixed",
        )
        self.h_trained = True
        out = {"h_train_nll": rep.train_nll, "h_holdout_nll": rep.holdout_nll, "h_holdout_mse": rep.holdout_mse,
               "h_epochs": float(rep.epochs)}
        if rep.holdout_idx is not None and rep.holdout_idx.numel():
            hold = rep.holdout_idx
            for name, mask in self.task.regions(obs[hold]).items():
                if bool(mask.any()):
                    out[f"h_holdout_mse_{name}"] = self.h.evaluate(x[hold][mask.to(x.device)], y[hold][mask.to(y.device)])[1]
        return out

    def fit_h_on(self, episodes: list[Episode]) -> dict[str, float]:
        """h refitted on ``episodes`` (T_pre's and adaptive ones): PETS after every adaptive episode,
        CASRL with ``ensemble.refit_in_adapt``."""
        both = EpisodicReplay(capacity=10**9)
        for e in episodes:
            both.add(e)
        return self.fit_h(both)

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
