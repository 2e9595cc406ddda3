"""The two gates on g's correction (H5 ``anp.evidence_gate``, H9 ``anp.validation_gate``; off in every preset).

Both scale g's mean residual by a weight w in [0, 1] before it is added to h, where the
episode's own transitions say g's correction does not help: the evidence gate by how far
h's residuals on the context exceed their T_pre level, the validation gate by the share of
g's held-out predictions on the context that fits h's residuals best.  ``CASRL`` mixes
them in; they read its g, h's normalisers (``g_xy``), its pre-training data and its
per-episode context (``context_xy``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from casrl.buffer import EpisodicReplay
    from casrl.config import Config
    from casrl.models.anp import ANP

__all__ = ["ResidualGates", "causal_window_sums"]


def causal_window_sums(values: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """For every t of a ``(T,)`` float64 sequence, the sum of ``values`` over [t-n, t) and how many
    there are: what a gate fitted on the causal context of each transition reads."""
    row = torch.cat([values.new_zeros(1), values.cumsum(0)])
    t = torch.arange(values.shape[0])
    lo = (t - n).clamp_min(0)
    return row[t] - row[lo], (t - lo).double()


class ResidualGates:
    """g's gates, as methods of the CASRL that mixes them in (its attributes are documented there)."""

    if TYPE_CHECKING:  # what the gates read of the CASRL they are mixed into
        g: ANP
        cfg: Config
        device: torch.device
        pretrain_data: EpisodicReplay
        _r_pre: torch.Tensor | None
        _ctx_x: torch.Tensor | None
        _ctx_y: torch.Tensor | None
        _ctx_vyu: torch.Tensor
        _ctx_vuu: torch.Tensor

        def g_xy(self, obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]: ...

        def context_xy(self, n: int) -> tuple[torch.Tensor, torch.Tensor] | None: ...

    # ---- anp.evidence_gate ----------------------------------------------------------
    def residual_ref(self) -> torch.Tensor:
        """h's mean squared residual on T_pre (in units of h's delta std), the gate's "h is right" level.

        It is derived from h and the pre-training data, both frozen during adaptation (a refit
        clears it), so it is recomputed after a resume rather than checkpointed.
        """
        if self._r_pre is None:
            eps = self.pretrain_data.episodes
            if not eps:
                raise ValueError("anp.evidence_gate needs the pre-training data")
            y = torch.cat([self.g_xy(e.obs, e.act, e.next_obs)[1] for e in eps])
            self._r_pre = y.pow(2).mean()
        return self._r_pre

    def evidence_weight(self, y_ctx: torch.Tensor | None) -> torch.Tensor:
        """The gate's w = max(0, 1 - r_pre / r_ctx) for one context's residual targets (1 without any).

        A shrinkage of g's correction towards zero: where h's residuals on this episode are at
        their T_pre level, h is right here and g's extrapolated residual only adds error (the
        audits found g worse than h at the nominal cell); where h's residuals are k times that
        level, g keeps 1 - 1/k of its correction.  It has no tuned constant.
        """
        if y_ctx is None or y_ctx.shape[0] == 0:
            return torch.ones(())
        return self._shrink(y_ctx.pow(2).mean())

    def _shrink(self, r_ctx: torch.Tensor) -> torch.Tensor:
        """w = max(0, 1 - r_pre / r_ctx) in ``r_ctx``'s dtype: the one formula both gate paths use."""
        r_ctx = r_ctx.clamp_min(torch.finfo(torch.float32).tiny)
        return (1.0 - self.residual_ref().to(r_ctx.dtype) / r_ctx).clamp_min(0.0)

    def causal_evidence_weights(self, y: torch.Tensor, n: int) -> torch.Tensor:
        """:meth:`evidence_weight` for every transition t of an episode with the causal context [t-n, t)."""
        total, count = causal_window_sums(y.pow(2).mean(1).double(), n)
        w = self._shrink(total / count.clamp_min(1))
        return torch.where(count > 0, w, torch.ones_like(w)).float()

    # ---- anp.validation_gate --------------------------------------------------------
    @torch.no_grad()
    def causal_means(self, x: torch.Tensor, y: torch.Tensor, n: int, targets: torch.Tensor | None = None) -> torch.Tensor:
        """g's mean residual at transitions ``targets`` (default: all) of one episode's ``x, y``, each
        predicted from the causal context [t-n, t) with z at its prior mean: a held-out prediction,
        since g never attends to the transition it predicts."""
        T = x.shape[0]
        rows = torch.arange(T) if targets is None else targets
        idx = torch.arange(T)
        mask = (idx[None, :] < rows[:, None]) & (idx[None, :] >= rows[:, None] - n)  # (targets, T context)
        k = rows.shape[0]
        xs = x.to(self.device)
        ctx = self.g.encode(xs[None].expand(k, -1, -1), y.to(self.device)[None].expand(k, -1, -1), mask.to(self.device))
        mean, _ = self.g.decode(ctx, xs[rows][:, None], ctx.prior_mu[:, None])
        return mean[:, 0].float()

    @staticmethod
    def least_squares_share(yu: torch.Tensor, uu: torch.Tensor) -> torch.Tensor:
        """w = clip(sum y.mu / sum mu.mu, 0, 1), elementwise over the sums given: the scale of g's predictions
        mu that fits h's residuals y best (1 where g predicted no correction at all, so there is nothing to scale)."""
        tiny = torch.finfo(torch.float32).tiny
        return torch.where(uu > tiny, (yu / uu.clamp_min(tiny)).clamp(0.0, 1.0), torch.ones_like(yu)).float()

    def causal_validation_weights(self, y: torch.Tensor, mean: torch.Tensor, n: int) -> torch.Tensor:
        """The validation gate's weight at every transition t of an episode: the share fitted on [t-n, t)
        from :meth:`causal_means`' held-out predictions ``mean`` (1 at t = 0)."""
        mu = mean.double().cpu()
        yu, _ = causal_window_sums((y.double() * mu).sum(1), n)
        uu, _ = causal_window_sums(mu.pow(2).sum(1), n)
        return self.least_squares_share(yu, uu)

    def validation_weight(self) -> torch.Tensor:
        """The validation gate's weight for the current context: each new transition is predicted once,
        when a control step first needs it (g and h do not change within an episode)."""
        n = self.cfg.planner.context_size
        if self.context_xy(n) is None:
            return torch.ones(())
        x, y = self._ctx_x, self._ctx_y
        done = self._ctx_vyu.shape[0]
        if done < x.shape[0]:
            mu = self.causal_means(x, y, n, torch.arange(done, x.shape[0])).double().cpu()
            self._ctx_vyu = torch.cat([self._ctx_vyu, (y[done:].double().cpu() * mu).sum(1)])
            self._ctx_vuu = torch.cat([self._ctx_vuu, mu.pow(2).sum(1)])
        return self.least_squares_share(self._ctx_vyu[-n:].sum(), self._ctx_vuu[-n:].sum())

    def gate_now(self) -> torch.Tensor | None:
        """The gate's weight for the current context, or None when no gate is on."""
        if self.cfg.anp.validation_gate:
            return self.validation_weight()
        if not self.cfg.anp.evidence_gate:
            return None
        recent = self.context_xy(self.cfg.planner.context_size)
        return self.evidence_weight(None if recent is None else recent[1])
