"""CASRL (Chen et al. 2021): prior ensemble h + ANP disturbance model g, constrained CEM-MPC.

h is learned in T_pre and then frozen (it is the *prior*); g learns the residual
``s' - h(s, a)`` from the episodic replay, conditioned on the current episode's
transitions, so adaptation at run time is inference (encoding the context), not
gradient steps.  Planning rolls out h + g (learned constraint) and h alone (prior
constraint) in one batch, and scores candidates by CVaR of the augmented return.
"""

from __future__ import annotations

import numpy as np
import torch

from casrl.buffer import Episode, EpisodicReplay, split_context_target
from casrl.config import Config
from casrl.envs.task import TaskSpec
from casrl.methods.base import masked_mse
from casrl.methods.g_gates import ResidualGates
from casrl.methods.model_based import LockstepCell, ModelBasedMethod
from casrl.models.anp import ANP, ANPContext
from casrl.models.planning_decoder import PlanningDecoder
from casrl.planning.rollout import JointStep, StepFn


class CASRL(ResidualGates, ModelBasedMethod):
    name = "casrl"
    learned_latent = True
    checkpointed = ("g", "g_opt", "replay", "g_ready")

    @classmethod
    def validate_config(cls, cfg: Config) -> None:
        super().validate_config(cfg)
        if cfg.planner.learned_propagation == "ensemble_mean":
            raise ValueError(
                "planner.learned_propagation=ensemble_mean is not defined for casrl: its learned particles carry "
                "their own latent z, so each would need every member's pass; use member_mean or sampled"
            )
        if cfg.anp.evidence_gate and not cls.pretrains:
            raise ValueError(
                f"anp.evidence_gate compares h's residuals on the episode with those on T_pre, and {cls.name} has no "
                "pre-training; leave the gate off"
            )

    def __init__(self, cfg: Config, task: TaskSpec, device: torch.device, seed: int) -> None:
        super().__init__(cfg, task, device, seed)
        ac = cfg.anp
        self.g = ANP(self.in_dim, task.obs_dim, ac.hidden, ac.latent_dim, ac.det_dim, ac.heads).to(device)
        self.g_opt = torch.optim.Adam(self.g.parameters(), lr=ac.lr)
        self.replay = EpisodicReplay(ac.replay_episodes)
        self.g_ready = False
        self._r_pre: torch.Tensor | None = None  # anp.evidence_gate's reference, derived from h and T_pre on demand
        # the last episode scored (its obs, act, next_obs) and its (x, y, n, causal means): see episode_causal_means
        self._episode_means_memo: tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, torch.Tensor, int, torch.Tensor]] | None = None

    # ---- g's data -----------------------------------------------------------------
    @torch.no_grad()
    def g_xy(self, obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """g's standardised inputs (h's input normaliser) and residual targets (in units of h's delta std).

        Sharing h's normalisers means the planner feeds g the very tensor it already
        built for h, and g's sigma floor means "10% of a typical state change".
        """
        x = self.g_input(self.h.in_norm.normalize(self.model_input(obs, act).to(self.device)))
        resid = next_obs.to(self.device) - self.h_mean_next(obs, act)
        return x.cpu(), (resid / self.h.out_norm.std).cpu()

    def g_input(self, xn: torch.Tensor) -> torch.Tensor:
        """h's standardised inputs as g sees them: clipped to ``anp.input_clip`` sigmas when set.

        h's normaliser comes from T_pre; where T_adapt moves a state T_pre holds still (the
        feeding patient's head), those inputs reach hundreds of sigmas and g, a ReLU network,
        extrapolates linearly.  Every path into g (its training data, the context, the
        metric and both planner steps) goes through here, so they all see the same tensor.
        """
        c = self.cfg.anp.input_clip
        return xn if c is None else xn.clamp(-c, c)

    def _cache_xy(self, episode: Episode) -> Episode:
        x, y = self.g_xy(episode.obs, episode.act, episode.next_obs)
        episode.extras["x"], episode.extras["y"] = x, y
        return episode

    def g_batch(self, episodes: list[Episode]) -> tuple[list[tuple[torch.Tensor, torch.Tensor]], list[torch.Tensor]]:
        """One training batch of g: ``anp.batch_episodes`` episodes drawn with replacement, each split into
        its target set (unpadded) and the rows of it that form the context, from ``self.generator`` alone.

        The draws are those of the padded batch this replaced (the same calls in the same order),
        so a run's numbers change only by float order.
        """
        ac = self.cfg.anp
        picks = torch.randint(len(episodes), (ac.batch_episodes,), generator=self.generator)
        targets, context_rows = [], []
        for i in picks.tolist():
            ep = episodes[i]
            weights = ep.extras["y"].pow(2).sum(-1) if ac.residual_targets else None
            ci, ti = split_context_target(ep.unsafe, self.generator, ac.max_context, ac.extra_targets, ac.prioritized,
                                          weights)
            where = torch.full((len(ep),), -1, dtype=torch.long)
            where[ti] = torch.arange(ti.numel())  # the targets are distinct transitions holding every context one
            rows = where[ci]
            if ci.numel() and int(rows.min()) < 0:  # split_context_target's contract: C is a subset of T
                raise AssertionError("a context transition is missing from the target set")
            targets.append((ep.extras["x"][ti], ep.extras["y"][ti]))
            context_rows.append(rows)
        return targets, context_rows

    def train_g(self, episodes: list[Episode], updates: int) -> dict[str, float]:
        if not episodes or updates == 0:
            return {}
        nll = kl = float("nan")
        self._episode_means_memo = None  # g changes: no earlier episode's causal means hold any more
        for _ in range(updates):
            targets, context_rows = self.g_batch(episodes)
            loss, info = self.g.elbo_loss_sets(targets, context_rows, generator=self.dev_gen)
            if not torch.isfinite(loss):
                raise FloatingPointError("ANP loss is not finite")
            self.g_opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.g.parameters(), 10.0)
            self.g_opt.step()
            nll, kl = info["nll"], info["kl"]
        self.g_ready = True
        return {"g_nll": nll, "g_kl": kl}

    # ---- planning -----------------------------------------------------------------
    def reset_context(self) -> None:
        super().reset_context()
        # g's inputs and targets of the episode's transitions so far (see context_xy)
        self._ctx_x: torch.Tensor | None = None
        self._ctx_y: torch.Tensor | None = None
        # anp.validation_gate: y.mu and mu.mu of each context transition's held-out prediction
        self._ctx_vyu = torch.zeros(0, dtype=torch.float64)
        self._ctx_vuu = torch.zeros(0, dtype=torch.float64)

    def context_xy(self, n: int) -> tuple[torch.Tensor, torch.Tensor] | None:
        """g's inputs and targets of the episode's last ``n`` transitions, or None before the first.

        Each transition's pair is computed once, when a control step first needs it: h and the
        normalisers do not change within an episode (h is frozen after pre-training, and the
        no-pretraining ablation fits its normalisers between episodes), so recomputing the
        whole context at every step, as the planner once did, gave the same rows at ~200x the
        cost.  The rows equal ``g_xy`` on the whole context up to float order.
        """
        if not self._ctx_obs or n <= 0:
            return None
        done = 0 if self._ctx_x is None else self._ctx_x.shape[0]
        if done < len(self._ctx_obs):
            new = (torch.as_tensor(np.stack(v[done:])) for v in (self._ctx_obs, self._ctx_act, self._ctx_next))
            x, y = self.g_xy(*new)
            self._ctx_x = x if self._ctx_x is None else torch.cat([self._ctx_x, x])
            self._ctx_y = y if self._ctx_y is None else torch.cat([self._ctx_y, y])
        return self._ctx_x[-n:], self._ctx_y[-n:]

    def context(self) -> ANPContext:
        recent = self.context_xy(self.cfg.planner.context_size)
        if recent is None:
            empty = torch.zeros(1, 0, self.in_dim, device=self.device)
            return self.g.encode(empty, torch.zeros(1, 0, self.task.obs_dim, device=self.device))
        x, y = recent
        return self.g.encode(x[None].to(self.device), y[None].to(self.device))

    def latents(self, ctx: ANPContext, generator: torch.Generator, out_scale: torch.Tensor | None
                ) -> tuple[PlanningDecoder, torch.Tensor]:
        """g's decoder for one control step's context, and one latent per particle drawn from ``generator``.

        The latents are ``(E, 1 or max pop, per, .)``: one z per particle (shared by every
        candidate with common random numbers), or on the decoder's fast path the decoder's first
        layer on z plus its bias (:meth:`PlanningDecoder.z_bias`), computed once per particle and
        fanned out per population by :meth:`latent_rows`.
        """
        layout = self.planner.layout
        E, per = layout.members, layout.learned_per
        crn = self.cfg.planner.common_random_numbers
        pop = max(self.cfg.cem.populations())
        z = self.g.sample_z(ctx, E * per if crn else E * pop * per, generator=generator)[0]  # one z per particle
        z = z.view(E, 1 if crn else pop, per, -1)
        z_flat = z.reshape(-1, z.shape[-1])
        decode = self.g.planning_decoder(ctx, z_flat, self.planner.compute_dtype, out_scale=out_scale)
        return decode, (z if decode.generic else decode.z_bias(z_flat).view(*z.shape[:3], -1))

    def latent_rows(self, src: torch.Tensor, pop: int) -> torch.Tensor:
        """:meth:`latents`' ``(E, [cells,] 1 or max pop, per, .)`` as one row per learned row of ``pop``
        candidates (per cell): member-major, then cell, candidate and particle, in the compute dtype."""
        lead = src.shape[:-3]
        z = src.expand(*lead, pop, *src.shape[-2:]) if self.cfg.planner.common_random_numbers else src[..., :pop, :, :]
        return z.reshape(-1, src.shape[-1]).to(self.planner.compute_dtype)

    def learned_step(self, ctx: ANPContext) -> StepFn:
        """h + g: one h pass over learned and prior rows together, one g decode over learned rows.

        The h snapshot and g's decoder (context, weights in the compute dtype) are built
        once here, for the ~100 steps of this control step.  One z per particle is drawn
        here too and held over the horizon and every CEM iteration; with common random
        numbers particle ``j`` of member ``e`` has the same z in every candidate.
        """
        layout = self.planner.layout
        E, per = layout.members, layout.learned_per
        pc = self.cfg.planner
        noise = self.cfg.anp.sample_noise and pc.learned_propagation == "sampled"
        std = self.h.out_norm.std
        gate = self.gate_now()
        view = self.planning_view()
        # without noise only g's mean residual is used: the decoder returns it in raw units (no sigma head);
        # the evidence gate scales that mean, so it folds into the same output scale
        scale = std if gate is None else std * gate.to(std)
        decode, src = self.latents(ctx, self.dev_gen, out_scale=None if noise else scale)
        z_rows: dict[int, torch.Tensor] = {}

        def rows_z(m: int) -> torch.Tensor:
            if m not in z_rows:
                z_rows[m] = self.latent_rows(src, m // per)
            return z_rows[m]

        def decode_rows(x: torch.Tensor, m: int) -> tuple[torch.Tensor, torch.Tensor | None]:
            return decode(x, rows_z(m)) if decode.generic else decode(x, zb=rows_z(m))

        def add_residual(nxt: torch.Tensor, resid: torch.Tensor, sigma: torch.Tensor | None, m: int) -> torch.Tensor:
            resid = resid.view(E, m, -1)
            if noise:
                if gate is not None:  # the gate scales g's mean, not its noise
                    resid = resid * gate.to(resid)
                resid = resid + sigma.view(E, m, -1) * self.noise_like(resid, per)
                nxt[:, :m].add_(resid * std)  # add_ on the view: `+=` would copy it back onto itself
            else:
                nxt[:, :m].add_(resid)  # already in raw units (out_scale)
            return nxt

        def step(both: torch.Tensor, act: torch.Tensor, m: int) -> torch.Tensor:
            nxt, xn = self.ensemble_step(both, act, view, m)
            if nxt is both:  # untrained h returns its input: do not write into the caller's state
                nxt = both.clone()
            resid, sigma = decode_rows(self.g_input(xn[:, :m].reshape(E * m, -1)), m)
            return add_residual(nxt, resid, sigma, m)

        def first(obs0: torch.Tensor, act0: torch.Tensor, lay, with_prior: bool) -> torch.Tensor:
            # every row of a candidate has the same input: h per candidate and member, g's query
            # and attention per candidate; only the decoder head sees the per-particle z
            x0 = self.first_inputs(obs0, act0)  # (pop, in)
            nxt = self.first_ensemble_step(obs0, x0, lay, with_prior, view)
            m = lay.rows
            x0 = self.g_input(x0)  # after h's step, which takes the unclipped inputs
            xd = x0.to(decode.dtype)
            fan = lambda t: t[None, :, None].expand(E, lay.pop, per, t.shape[-1]).reshape(E * m, -1)  # noqa: E731
            if decode.generic:
                resid, sigma = decode(fan(x0), rows_z(m))
            else:
                resid, sigma = decode.head(fan(decode.attention(xd)), fan(xd), zb=rows_z(m))
            return add_residual(nxt, resid, sigma, m)

        return JointStep(step, first if pc.first_step_once else None)

    def plans_with_prior(self, transitions_seen: int) -> bool:
        pc = self.cfg.planner
        return pc.prior_constraint and (pc.prior_constraint_until is None or transitions_seen < pc.prior_constraint_until)

    def lockstep_step(self, cells: list[LockstepCell]) -> StepFn:
        """:meth:`learned_step` for ``B`` cells at once: h and g's MLPs over every cell's rows, g's
        cross-attention per cell against that cell's context, each cell's z from its own generator.

        The planner lays the cells out cell-major within each member's rows (``plan_many``), so
        a step's ``m`` learned rows per member are ``B`` equal blocks.  Lockstep rollouts carry
        no noise (``validate_config``), so g returns its mean residual in raw units.
        """
        if not self.g_ready:
            return self.h_step()
        layout = self.planner.layout
        E, per, B = layout.members, layout.learned_per, len(cells)
        pc = self.cfg.planner
        dtype = self.planner.compute_dtype
        decs, zbs, gates = [], [], []
        for cell in cells:
            with self.as_cell(cell):
                ctx = self.context()
                gates.append(self.gate_now())
            dec, zb = self.latents(ctx, cell.generator, out_scale=self.h.out_norm.std)
            if dec.generic:
                raise AssertionError("a lockstep cell's context is one unmasked set")
            decs.append(dec)
            zbs.append(zb)
        if len({d.ctx.empty for d in decs}) != 1:
            raise AssertionError("lockstep cells have contexts of different lengths")
        zb_all = torch.stack(zbs, 1)  # (E, B, 1 or max pop, per, hidden)
        view = self.planning_view()
        head, empty = decs[0], decs[0].ctx.empty  # the decoder's weights are the same in every cell's
        # the evidence gate differs by cell: one weight per cell block of the learned rows
        cell_w = None if gates[0] is None else torch.stack(gates).to(self.device, dtype)[None, :, None, None]

        def add_gated(nxt: torch.Tensor, resid: torch.Tensor, m: int) -> None:
            if cell_w is None:
                nxt[:, :m].add_(resid.view(E, m, -1))
            else:
                nxt[:, :m].add_((resid.view(E, B, m // B, -1) * cell_w).view(E, m, -1))
        z_rows: dict[int, torch.Tensor] = {}

        def rows_zb(m: int) -> torch.Tensor:
            if m not in z_rows:
                z_rows[m] = self.latent_rows(zb_all, m // (B * per))
            return z_rows[m]

        def attend(xd: torch.Tensor, lead: int) -> torch.Tensor:
            """Cross-attention of ``(lead * B * n, in)`` rows, laid out (lead, cell, n), each against its cell's context."""
            if empty:
                return xd.new_zeros(xd.shape[0], self.g.det_dim, dtype=torch.float32)
            q = head.queries(xd).view(lead, B, -1, head.model.heads * head.model.dk)
            outs = [decs[b].attend(q[:, b].reshape(-1, q.shape[-1])).view(lead, q.shape[2], -1) for b in range(B)]
            return torch.stack(outs, 1).reshape(xd.shape[0], -1)

        def step(both: torch.Tensor, act: torch.Tensor, m: int) -> torch.Tensor:
            nxt, xn = self.ensemble_step(both, act, view, m)
            if nxt is both:
                nxt = both.clone()
            xd = self.g_input(xn[:, :m].reshape(E * m, -1)).to(dtype)
            resid, _ = head.head(attend(xd, E), xd, zb=rows_zb(m))
            add_gated(nxt, resid, m)
            return nxt

        def first(obs0: torch.Tensor, act0: torch.Tensor, lay, with_prior: bool) -> torch.Tensor:
            x0 = self.first_inputs(obs0, act0)  # (pop, in): cell-major candidates
            nxt = self.first_ensemble_step(obs0, x0, lay, with_prior, view)
            m = lay.rows
            xd = self.g_input(x0).to(dtype)
            fan = lambda t: t[None, :, None].expand(E, lay.pop, per, t.shape[-1]).reshape(E * m, -1)  # noqa: E731
            resid, _ = head.head(fan(attend(xd, 1)), fan(xd), zb=rows_zb(m))
            add_gated(nxt, resid, m)
            return nxt

        return JointStep(step, first if pc.first_step_once else None)

    def act(self, obs: np.ndarray, phase: str) -> np.ndarray:
        if phase == "pretrain":
            return self.pretrain_act(obs)
        with torch.no_grad():
            step = self.learned_step(self.context()) if self.g_ready else self.h_step()
        return self.plan(obs, step, with_prior=self.plans_with_prior(self.transitions_seen()))

    # ---- learning -----------------------------------------------------------------
    def end_episode(self, episode: Episode, phase: str) -> dict[str, float]:
        if phase == "pretrain":
            return self.end_pretrain_episode(episode)
        if phase == "eval":
            return {}
        if not self.h_trained and not self.replay.episodes:
            # no pre-training: standardise g's inputs and targets by the first adaptive episode
            x = self.model_input(episode.obs, episode.act)
            self.h.in_norm.fit(x), self.h.out_norm.fit(episode.next_obs - episode.obs)
        refit_on = self.cfg.ensemble.refit_in_adapt
        self.replay.add(episode if refit_on else self._cache_xy(episode))  # a refit computes every episode's anew
        refit = self.refit_h() if refit_on else {}
        return {**refit, **self.train_g(self.replay.episodes, self.adapt_updates())}

    def refit_h(self) -> dict[str, float]:
        """``ensemble.refit_in_adapt``: h learns on T_pre and g's replay of adaptive episodes (the last
        ``anp.replay_episodes``), as PETS's does.

        A deviation from the paper, which freezes h after T_pre: here the prior keeps
        learning and g learns the residual of the *current* h, so every replayed episode's
        residual targets (and g's inputs, standardised by h's refitted normaliser) are
        computed again against the new h before g's updates.
        """
        info = self.fit_h_on(self.pretrain_data.episodes + self.replay.episodes)
        self._r_pre = None  # the gate's reference belongs to the h it was computed for
        self._episode_means_memo = None  # and y is h's residual
        for e in self.replay.episodes:
            self._cache_xy(e)
        return info

    def adapt_updates(self) -> int:
        """g's updates after one adaptive episode: the per-episode budget, raised to meet the run's floor."""
        ac, n = self.cfg.anp, max(1, self.cfg.adapt_episodes)
        return max(ac.updates_per_episode, -(-ac.min_total_updates // n))

    def end_phase(self, phase: str) -> None:
        if phase == "pretrain" and self.h_trained:
            # g_0: learn "no residual" on T_pre so the untrained ANP does not inject noise
            eps = [self._cache_xy(e) for e in self.pretrain_data.episodes]
            self.train_g(eps, self.cfg.anp.pretrain_updates)
            if self.cfg.anp.replay_pretrain:
                # g keeps seeing where the residual is ~0 (e.g. balancing at nominal parameters),
                # where the early adaptive episodes have no data and g would otherwise extrapolate
                for e in eps:
                    self.replay.add(e)
                if self.cfg.anp.replay_pretrain_pinned:
                    self.replay.pin()

    def component_errors(self, episode: Episode) -> dict[str, float]:
        """h alone on the transitions ``prediction_errors`` scores h + g on, once g is trained (before, they are equal)."""
        if not self.g_ready:
            return {}
        safe, unsafe = self.h_prediction_errors(episode)
        out = {"prior_mse_safe": safe, "prior_mse_unsafe": unsafe}
        if self.cfg.anp.evidence_gate:  # how much of g the gate let through, over the episode's causal contexts
            _, y = self.g_xy(episode.obs, episode.act, episode.next_obs)
            out["evidence_w"] = float(self.causal_evidence_weights(y, max(1, self.cfg.planner.context_size)).mean())
        if self.cfg.anp.validation_gate:
            _, y, n, mean = self.episode_causal_means(episode)
            out["validation_w"] = float(self.causal_validation_weights(y, mean, n).mean())
        return out

    def episode_causal_means(self, episode: Episode) -> tuple[torch.Tensor, torch.Tensor, int, torch.Tensor]:
        """g's inputs, targets, context length and :meth:`causal_means` for a whole episode, kept for the episode
        last asked about until g next trains: the run scores an episode (``prediction_errors``) and then reads
        the gate's weight on it (``component_errors``) with the same g, and the T x T encoding is the costly part."""
        key = (episode.obs, episode.act, episode.next_obs)  # what they depend on: not the unsafe flags, so
        memo = self._episode_means_memo                      # an episode's masked views share one encoding
        if memo is not None and all(a is b for a, b in zip(memo[0], key)):
            return memo[1]
        x, y = self.g_xy(*key)
        n = max(1, self.cfg.planner.context_size)
        out = (x, y, n, self.causal_means(x, y, n))
        self._episode_means_memo = (key, out)
        return out

    @torch.no_grad()
    def prediction_errors(self, episode: Episode) -> tuple[float, float]:
        """h + g with a causal context: predicting transition t sees transitions [t-n, t) only."""
        if not self.g_ready:
            return self.h_prediction_errors(episode)
        _, y, n, resid = self.episode_causal_means(episode)
        # score the model the planner rolls out: g's mean as gated by the same context
        if self.cfg.anp.evidence_gate:
            resid = resid * self.causal_evidence_weights(y, n)[:, None].to(resid)
        if self.cfg.anp.validation_gate:
            resid = resid * self.causal_validation_weights(y, resid, n)[:, None].to(resid)
        pred = self.h_mean_next(episode.obs, episode.act) + resid * self.h.out_norm.std
        return masked_mse(pred.cpu(), episode.next_obs, episode.unsafe)


class CASRLNoPrior(CASRL):
    """Ablation (the paper's fourth baseline): no prior safety constraint terms."""

    name = "casrl-no-prior"
    preset = {"all": {"planner": {"prior_constraint": False}}}


class CASRLNoPrioritized(CASRL):
    """Ablation (paper Fig. 7): uniform context/target sampling in ANP training."""

    name = "casrl-no-prioritized"
    preset = {"all": {"anp": {"prioritized": False}}}


class CASRLNoPretrain(CASRL):
    """Ablation (paper Fig. 6): no pre-training phase.

    Without T_pre data there is no prior model to learn, so h becomes the
    "nothing changes" model s' = s: g must then learn the whole state change from the
    adaptive episodes, and the prior constraint degenerates to "the current state is
    safe" (the prior rollout never moves), which the planner cannot violate by choice
    of actions.  Its standardisation is fitted on the first adaptive episode.
    """

    name = "casrl-no-pretrain"
    pretrains = False
