"""Attentive Neural Process (Kim et al., 2019): the disturbance model ``g`` of CASRL.

The planner asks the model for predictions at ~10,000 rows (population x particles)
about a hundred times per control step, always against the same context.  The
model is therefore split into ``encode`` (once per control step: everything that
depends only on the context, including the per-head attention keys and values) and
``decode`` (hot path: a query MLP, one batched cross-attention against the cached
keys/values, and the decoder MLP).  The context is never broadcast to every target
row; the attention scores are the only ``Nt x Nc`` tensor ever built.

Architectural choices not fixed by the paper, and why:

* One self-attention block (multi-head attention + feed-forward, each with a
  residual connection and LayerNorm, as in the Transformer that Kim et al. borrow)
  in each encoder path.  It is permutation-equivariant, so the context stays a set.
* The cross-attention output projection has no bias, so an empty context (or a
  batch row whose mask is all False) gives ``r_target == 0`` exactly.  The decoder's
  first layer has a bias, so nothing is lost.
* The prior for an empty context is a fixed N(0, I) rather than a learned one: it
  is what the posterior KL is measured against when training from zero points and
  it keeps "no information" from meaning "whatever the last batch suggested".
* ``heads`` must divide both ``det_dim`` and ``latent_dim``; otherwise the
  constructor raises instead of silently changing the head count.
* ``decode`` always returns float32 mean/sigma, also under bf16 autocast: the
  output layer is tiny, and the planner's cost sums are better done in float32.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from casrl.models.attention import SelfAttentionBlock, SetIndex, attend, attend_sets
from casrl.models.mlp import mlp

if TYPE_CHECKING:
    from casrl.models.planning_decoder import PlanningDecoder

__all__ = ["ANP", "ANPContext"]

#: the predictive sigma's floor, in the units of ``y``
SIGMA_FLOOR = 0.1


@dataclass
class ANPContext:
    """Everything ``decode`` needs from a context, computed once by ``ANP.encode``."""

    prior_mu: Tensor  # (B, latent)      latent path q(z | C)
    prior_sigma: Tensor  # (B, latent)
    keys: Tensor  # (B, H, Nc, dk)    per-head keys, pre-scaled by 1/sqrt(dk)
    values: Tensor  # (B, H, Nc, dv)  per-head values, zero at padded points
    mask: Tensor | None  # (B, Nc) bool, True = real point; None = all real
    empty: bool  # True when the context has no points at all

    @property
    def batch_size(self) -> int:
        return self.prior_mu.shape[0]


# Cross-attention is done in row blocks so that no score tensor exceeds this many
# entries (128 MB); the planner's 10,000 x 200 x 4 heads (8M) is a single block.
_MAX_SCORES = 2**25


class ANP(nn.Module):
    """Attentive Neural Process with a deterministic (attentive) and a latent path.

    ``y`` should be roughly standardised by the caller: the predictive sigma has a
    floor of 0.1 in the units of ``y``.
    """

    def __init__(
        self,
        x_dim: int,
        y_dim: int,
        hidden: Sequence[int] = (128, 128),
        latent_dim: int = 8,
        det_dim: int = 8,
        heads: int = 4,
        self_attention: bool = True,
    ) -> None:
        super().__init__()
        if det_dim % heads or latent_dim % heads:
            raise ValueError(f"heads={heads} must divide det_dim={det_dim} and latent_dim={latent_dim}")
        hidden = list(hidden)
        self.x_dim, self.y_dim = x_dim, y_dim
        self.latent_dim, self.det_dim, self.heads = latent_dim, det_dim, heads
        self.dk = det_dim // heads
        ff = hidden[-1] if hidden else max(det_dim, latent_dim)

        # Deterministic path.
        self.det_encoder = mlp(x_dim + y_dim, det_dim, hidden, "relu")
        self.det_self = SelfAttentionBlock(det_dim, heads, ff) if self_attention else None
        self.query_mlp = mlp(x_dim, det_dim, hidden, "relu")  # shared by keys and queries
        self.w_q = nn.Linear(det_dim, det_dim)
        self.w_k = nn.Linear(det_dim, det_dim)
        self.w_v = nn.Linear(det_dim, det_dim)
        self.w_o = nn.Linear(det_dim, det_dim, bias=False)  # zero in -> zero out (empty context)

        # Latent path.
        self.lat_encoder = mlp(x_dim + y_dim, latent_dim, hidden, "relu")
        self.lat_self = SelfAttentionBlock(latent_dim, heads, ff) if self_attention else None
        self.lat_head = mlp(latent_dim, 2 * latent_dim, [ff], "relu")

        # Decoder.
        self.decoder = mlp(det_dim + latent_dim + x_dim, 2 * y_dim, hidden, "relu")

    # ------------------------------------------------------------------ encoding
    @staticmethod
    def _clean(x: Tensor, y: Tensor, mask: Tensor | None) -> tuple[Tensor, Tensor, Tensor | None]:
        """Zero padded points (so NaN/inf garbage cannot leak) and drop trivial masks."""
        if mask is None:
            return x, y, None
        mask = mask.to(torch.bool)
        if bool(mask.all()):
            return x, y, None
        m = mask[..., None]
        return x.masked_fill(~m, 0.0), y.masked_fill(~m, 0.0), mask

    def _latent(self, x: Tensor, y: Tensor, mask: Tensor | None) -> tuple[Tensor, Tensor]:
        """q(z | points): masked mean of self-attended embeddings -> (mu, sigma)."""
        b = x.shape[0]
        if x.shape[1] == 0:
            zeros = x.new_zeros(b, self.latent_dim)
            return zeros, torch.ones_like(zeros)
        h = self.lat_encoder(torch.cat([x, y], dim=-1))
        if self.lat_self is not None:
            h = self.lat_self(h, mask)
        if mask is None:
            pooled = h.mean(dim=1)
            has_any = None
        else:
            w = mask.to(h.dtype)[..., None]
            count = w.sum(dim=1)
            pooled = (h * w).sum(dim=1) / count.clamp_min(1.0)
            has_any = count > 0
        mu, raw = self.lat_head(pooled).chunk(2, dim=-1)
        sigma = SIGMA_FLOOR + (1 - SIGMA_FLOOR) * torch.sigmoid(raw)
        if has_any is not None:  # rows without points fall back to the N(0, I) prior
            mu = torch.where(has_any, mu, torch.zeros_like(mu))
            sigma = torch.where(has_any, sigma, torch.ones_like(sigma))
        return mu, sigma

    def encode(self, x_c: Tensor, y_c: Tensor, mask: Tensor | None = None) -> ANPContext:
        """Encode a (possibly padded, possibly empty) context once per control step."""
        b, nc = x_c.shape[:2]
        if nc == 0:
            mu, sigma = self._latent(x_c, y_c, None)
            keys = x_c.new_zeros(b, self.heads, 0, self.dk)
            return ANPContext(mu, sigma, keys, keys.clone(), None, True)
        x_c, y_c, mask = self._clean(x_c, y_c, mask)
        mu, sigma = self._latent(x_c, y_c, mask)

        s = self.det_encoder(torch.cat([x_c, y_c], dim=-1))
        if self.det_self is not None:
            s = self.det_self(s, mask)
        keys = self.w_k(self.query_mlp(x_c)).view(b, nc, self.heads, self.dk).transpose(1, 2)
        keys = keys * self.dk**-0.5
        values = self.w_v(s).view(b, nc, self.heads, self.dk).transpose(1, 2)
        if mask is not None:  # zero padding so it cannot reach any attention weight
            keys = keys.masked_fill(~mask[:, None, :, None], 0.0)
            values = values.masked_fill(~mask[:, None, :, None], 0.0)
        keys, values = keys.contiguous(), values.contiguous()
        return ANPContext(mu, sigma, keys, values, mask, False)

    def sample_z(self, ctx: ANPContext, n: int, generator: torch.Generator | None = None) -> Tensor:
        """(B, n, latent) reparametrised draws from q(z | C)."""
        mu, sigma = ctx.prior_mu, ctx.prior_sigma
        eps = torch.randn(
            (mu.shape[0], n, mu.shape[1]), generator=generator, device=mu.device, dtype=mu.dtype
        )
        return mu[:, None, :] + sigma[:, None, :] * eps

    # ------------------------------------------------------------------ decoding
    def _cross_attend(self, ctx: ANPContext, x_t: Tensor) -> Tensor:
        b, nt = x_t.shape[:2]
        q = self.w_q(self.query_mlp(x_t)).view(b, nt, self.heads, self.dk).transpose(1, 2)
        rows = max(1, _MAX_SCORES // (b * self.heads * ctx.keys.shape[2]))
        if nt <= rows:
            att = attend(q, ctx.keys, ctx.values, ctx.mask)
        else:
            blocks = [attend(q[:, :, i : i + rows], ctx.keys, ctx.values, ctx.mask) for i in range(0, nt, rows)]
            att = torch.cat(blocks, dim=2)
        return self.w_o(att.transpose(1, 2).reshape(b, nt, self.det_dim))

    def decode(self, ctx: ANPContext, x_t: Tensor, z: Tensor) -> tuple[Tensor, Tensor]:
        """Predictive mean and sigma (float32) at ``x_t`` (B, Nt, x_dim) given one z per row.

        ``z`` is (B, Nt, latent); (B, 1, latent) or (B, latent) are broadcast over the
        rows.  A context encoded with B = 1 may be decoded against x_t with any batch
        size: rows are independent given the context, so they are folded into one.
        """
        b, nt = x_t.shape[:2]
        if z.dim() == 2:
            z = z[:, None, :]
        if z.shape[1] != nt:
            z = z.expand(-1, nt, -1)
        cb = ctx.batch_size
        if cb == 1 and b > 1:
            z = z.expand(b, -1, -1) if z.shape[0] == 1 else z
            mean, sigma = self.decode(ctx, x_t.reshape(1, b * nt, -1), z.reshape(1, b * nt, -1))
            return mean.view(b, nt, -1), sigma.view(b, nt, -1)
        if cb != b:
            raise ValueError(f"context batch {cb} does not match target batch {b}")
        if ctx.empty or nt == 0:
            r = x_t.new_zeros(b, nt, self.det_dim)
        else:
            r = self._cross_attend(ctx, x_t)
        out = self.decoder(torch.cat([r, z.to(r.dtype), x_t.to(r.dtype)], dim=-1)).float()
        mean, raw = out.chunk(2, dim=-1)
        return mean, SIGMA_FLOOR + (1 - SIGMA_FLOOR) * F.softplus(raw)

    def planning_decoder(
        self, ctx: ANPContext, z: Tensor, dtype: torch.dtype = torch.float32, out_scale: Tensor | None = None
    ) -> PlanningDecoder:
        """``decode`` against one fixed context and fixed per-row z, specialised for the planner."""
        from casrl.models.planning_decoder import PlanningDecoder

        return PlanningDecoder(self, ctx, z, dtype, out_scale)

    # ------------------------------------------------------------------ objectives
    def elbo_loss(
        self,
        x_c: Tensor,
        y_c: Tensor,
        x_t: Tensor,
        y_t: Tensor,
        mask_c: Tensor | None = None,
        mask_t: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, dict[str, float]]:
        """Negative ELBO per target point, averaged over the batch.

        As in Kim et al., the targets are expected to include the context points:
        z is drawn from the posterior q(z | T) (= q(z | C, T)), the KL is taken
        against the context-only prior q(z | C), which is what prediction uses.
        """
        ctx = self.encode(x_c, y_c, mask_c)
        xt, yt, mt = self._clean(x_t, y_t, mask_t)
        post_mu, post_sigma = self._latent(xt, yt, mt)
        eps = torch.randn(post_mu.shape, generator=generator, device=post_mu.device, dtype=post_mu.dtype)
        z = (post_mu + post_sigma * eps)[:, None, :]
        mean, sigma = self.decode(ctx, xt, z)
        logp = torch.distributions.Normal(mean, sigma).log_prob(yt.float()).sum(-1)  # (B, Nt)
        if mt is None:
            n_t = torch.full((logp.shape[0],), float(logp.shape[1]), device=logp.device)
            nll_sum = -logp.sum(-1)
        else:
            w = mt.to(logp.dtype)
            n_t = w.sum(-1).clamp_min(1.0)
            nll_sum = -(logp * w).sum(-1)
        kl = torch.distributions.kl_divergence(
            torch.distributions.Normal(post_mu, post_sigma),
            torch.distributions.Normal(ctx.prior_mu, ctx.prior_sigma),
        ).sum(-1)  # (B,)
        loss = ((nll_sum + kl) / n_t).mean()
        return loss, {"nll": float((nll_sum / n_t).mean().detach()), "kl": float(kl.mean().detach())}

    def _pool_latent(self, h: Tensor, sets: SetIndex) -> tuple[Tensor, Tensor]:
        """``_latent`` after its encoder, on stacked sets' encoded rows ``(sum n_i, latent)`` -> per-set ``(mu, sigma)``."""
        if self.lat_self is not None:
            h = self.lat_self.forward_sets(h, sets)
        sizes = torch.tensor(sets.sizes, device=h.device, dtype=h.dtype)[:, None]
        pooled = sets.sums(h) / sizes.clamp_min(1.0)
        mu, raw = self.lat_head(pooled).chunk(2, dim=-1)
        sigma = SIGMA_FLOOR + (1 - SIGMA_FLOOR) * torch.sigmoid(raw)
        if min(sets.sizes) == 0:  # sets without points fall back to the N(0, I) prior
            has_any = sizes > 0
            mu = torch.where(has_any, mu, torch.zeros_like(mu))
            sigma = torch.where(has_any, sigma, torch.ones_like(sigma))
        return mu, sigma

    def elbo_loss_sets(
        self,
        targets: Sequence[tuple[Tensor, Tensor]],
        context_rows: Sequence[Tensor],
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, dict[str, float]]:
        """:meth:`elbo_loss` on a batch of unpadded sets: target set ``i`` is ``targets[i] = (x_t, y_t)`` and
        its context is the rows ``context_rows[i]`` of it (``elbo_loss``'s targets include the context).

        The same loss as ``elbo_loss`` on the padded batch (same maths, the same draws from
        ``generator``), computed without padding: the networks run once over the stacked
        real points and the attention per set.  g's training batches hold sets of 1 to 250
        points padded to the largest, which spent most of an update's work on padding.  The
        row-wise networks that read both sets (the latent encoder, the query MLP that makes
        keys and queries) run on the target rows only, and the context rows take theirs.
        """
        dev = self.w_o.weight.device
        xt = torch.cat([t[0] for t in targets]).to(dev)
        yt = torch.cat([t[1] for t in targets]).to(dev)
        ts = SetIndex.of([t[0].shape[0] for t in targets], dev)
        cs = SetIndex.of([r.shape[0] for r in context_rows], dev)
        offsets = [0]
        for k in ts.sizes[:-1]:
            offsets.append(offsets[-1] + k)
        rows = torch.cat([r.to(dev, torch.long) + o for r, o in zip(context_rows, offsets)])  # context rows in the stack
        heads, dk = self.heads, self.dk
        xyt = torch.cat([xt, yt], dim=-1)
        lat_t = self.lat_encoder(xyt)
        query_t = self.query_mlp(xt)
        # context: q(z | C), and the per-head keys and values of the deterministic path
        prior_mu, prior_sigma = self._pool_latent(lat_t.index_select(0, rows), cs)
        s = self.det_encoder(xyt.index_select(0, rows))
        if self.det_self is not None:
            s = self.det_self.forward_sets(s, cs)
        keys = self.w_k(query_t.index_select(0, rows)).view(-1, heads, dk).transpose(0, 1)  # (H, sum n_c, dk)
        values = self.w_v(s).view(-1, heads, dk).transpose(0, 1)
        # targets: z from the posterior q(z | T), one draw per set
        post_mu, post_sigma = self._pool_latent(lat_t, ts)
        eps = torch.randn(post_mu.shape, generator=generator, device=post_mu.device, dtype=post_mu.dtype)
        z = ts.rows_of(post_mu + post_sigma * eps)  # (sum n_t, latent)
        q = self.w_q(query_t).view(-1, heads, dk).transpose(0, 1)
        att = attend_sets(q, keys, values, ts, dk**-0.5, keys=cs)  # (H, sum n_t, dv)
        r = self.w_o(att.transpose(0, 1).reshape(-1, self.det_dim))
        out = self.decoder(torch.cat([r, z.to(r.dtype), xt.to(r.dtype)], dim=-1)).float()
        mean, raw = out.chunk(2, dim=-1)
        sigma = SIGMA_FLOOR + (1 - SIGMA_FLOOR) * F.softplus(raw)
        logp = _normal_log_prob(mean, sigma, yt.float()).sum(-1)  # (sum n_t,)
        n_t = torch.tensor(ts.sizes, device=logp.device, dtype=logp.dtype).clamp_min(1.0)
        nll_sum = -ts.sums(logp)
        kl = _normal_kl(post_mu, post_sigma, prior_mu, prior_sigma).sum(-1)  # (B,)
        loss = ((nll_sum + kl) / n_t).mean()
        return loss, {"nll": float((nll_sum / n_t).mean().detach()), "kl": float(kl.mean().detach())}

    def log_likelihood(
        self,
        x_c: Tensor,
        y_c: Tensor,
        x_t: Tensor,
        y_t: Tensor,
        n_z: int = 1,
        generator: torch.Generator | None = None,
        mask_c: Tensor | None = None,
    ) -> Tensor:
        """Predictive log p(y_t | x_t, C) per target point, (B, Nt).

        With ``n_z > 0`` the density is averaged over ``n_z`` prior draws (a
        log-mean-exp); with ``n_z == 0`` z is the prior mean.
        """
        ctx = self.encode(x_c, y_c, mask_c)
        b, nt = x_t.shape[:2]
        if n_z == 0:
            mean, sigma = self.decode(ctx, x_t, ctx.prior_mu[:, None, :])
            return torch.distributions.Normal(mean, sigma).log_prob(y_t.float()).sum(-1)
        z = self.sample_z(ctx, n_z, generator)  # (B, n_z, latent)
        z_rows = z[:, :, None, :].expand(-1, -1, nt, -1).reshape(b, n_z * nt, -1)
        x_rows = x_t[:, None].expand(-1, n_z, -1, -1).reshape(b, n_z * nt, -1)
        mean, sigma = self.decode(ctx, x_rows, z_rows)
        y_rows = y_t[:, None].expand(-1, n_z, -1, -1).reshape(b, n_z * nt, -1).float()
        logp = torch.distributions.Normal(mean, sigma).log_prob(y_rows).sum(-1).view(b, n_z, nt)
        return torch.logsumexp(logp, dim=1) - math.log(n_z)


def _normal_log_prob(mean: Tensor, sigma: Tensor, y: Tensor) -> Tensor:
    """``Normal(mean, sigma).log_prob(y)``: torch.distributions' own expression, without its argument checks.

    The checks (sigma > 0 and finite values) read a value back per call; sigma is at least
    the floor by construction.
    """
    var = sigma**2
    return -((y - mean) ** 2) / (2 * var) - sigma.log() - math.log(math.sqrt(2 * math.pi))


def _normal_kl(mu_p: Tensor, sigma_p: Tensor, mu_q: Tensor, sigma_q: Tensor) -> Tensor:
    """``kl_divergence(Normal(mu_p, sigma_p), Normal(mu_q, sigma_q))``: torch.distributions' expression."""
    var_ratio = (sigma_p / sigma_q).pow(2)
    t1 = ((mu_p - mu_q) / sigma_q).pow(2)
    return 0.5 * (var_ratio + t1 - 1 - var_ratio.log())
