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

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from casrl.models.ensemble import fused_linear_available, linear_act, split_last

__all__ = ["ANP", "ANPContext", "PlanningDecoder", "SetIndex"]

_SIGMA_FLOOR = 0.1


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


def _mlp(sizes: Sequence[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


# Largest |q| * max|k| for which the score shift below is used (see ``_attend``).
_SHIFT_BOUND = 30.0
# Cross-attention is done in row blocks so that no score tensor exceeds this many
# entries (128 MB); the planner's 10,000 x 200 x 4 heads (8M) is a single block.
_MAX_SCORES = 2**25


def _attend(q: Tensor, k: Tensor, v: Tensor, key_mask: Tensor | None) -> Tensor:
    """Multi-head scaled dot-product attention, keys already scaled by 1/sqrt(dk).

    q (B, H, Nq, dk), k (B, H, Nk, dk), v (B, H, Nk, dv), key_mask (B, Nk) with
    True = real key -> (B, H, Nq, dv).  Always computed in float32 (also under
    autocast): with dk = 2 the matmuls are memory-bound, so bf16 buys nothing here
    and would cost accuracy in the exponent.

    Why not ``torch.softmax``: on the planner's shape (10,000 queries x 200 keys x 4
    heads) the cost is passes over the 8M-entry score tensor.  Shifting each score
    by the Cauchy-Schwarz bound ``c = |q| max_j |k_j|`` (folded into the score
    matmul as an extra column) makes every exponent <= 0 without a max-reduction,
    and appending the key mask as an extra value column yields the softmax
    denominator from the same matmul that yields the numerator: three passes
    instead of five, ~2x faster than softmax and than CPU SDPA.  When the bound is
    so large that exp(-2c) could underflow, the usual max-shift is used instead.
    Padded keys get zero weight exactly; a row without any real key returns 0.
    """
    with torch.autocast(device_type=q.device.type, enabled=False):
        q, k, v = q.float(), k.float(), v.float()
        b, h, nk, _ = k.shape
        dv = v.shape[-1]
        if key_mask is None:
            col = k.new_ones(b, h, nk, 1)
        else:
            m = key_mask[:, None, :, None]
            k = k.masked_fill(~m, 0.0)
            v = v.masked_fill(~m, 0.0)
            col = m.to(v.dtype).expand(b, h, nk, 1)
        va = torch.cat([v, col], dim=-1)  # last column sums the weights of real keys
        c = q.detach().norm(dim=-1, keepdim=True) * k.detach().norm(dim=-1).amax(-1)[..., None, None]
        if float(c.max()) <= _SHIFT_BOUND:
            qa = torch.cat([q, -c], dim=-1)
            ka = torch.cat([k, k.new_ones(b, h, nk, 1)], dim=-1)
            w = torch.matmul(qa, ka.transpose(-1, -2))
        else:
            w = torch.matmul(q, k.transpose(-1, -2))
            if key_mask is not None:
                safe = key_mask | ~key_mask.any(dim=-1, keepdim=True)
                w = w.masked_fill(~safe[:, None, None, :], float("-inf"))
            w = w - w.detach().amax(dim=-1, keepdim=True)
        w = w.exp() if w.requires_grad else w.exp_()
        out = torch.matmul(w, va)
        return out[..., :dv] / out[..., dv:].clamp_min(1e-30)


@dataclass(frozen=True)
class SetIndex:
    """Where each of several sets lies in a stack of their rows (g's training batch, unpadded).

    ``sizes`` are the sets' row counts in order; ``segments`` the set of each row, for the
    per-set sums (``index_add_``), built once per batch.
    """

    sizes: tuple[int, ...]
    segments: Tensor  # (sum sizes,) long

    @classmethod
    def of(cls, sizes: Sequence[int], device: torch.device | str = "cpu") -> SetIndex:
        sizes = tuple(int(k) for k in sizes)
        segments = torch.repeat_interleave(torch.arange(len(sizes), device=device), torch.tensor(sizes, device=device))
        return cls(sizes, segments)

    @property
    def count(self) -> int:
        return len(self.sizes)

    def sums(self, rows: Tensor) -> Tensor:
        """Per-set sums of ``(sum sizes, ...)`` rows -> ``(count, ...)`` (a set without rows sums to 0)."""
        out = rows.new_zeros(self.count, *rows.shape[1:])
        return out.index_add_(0, self.segments, rows)

    def rows_of(self, per_set: Tensor) -> Tensor:
        """``(count, ...)`` per-set values -> one per row ``(sum sizes, ...)``."""
        return per_set.index_select(0, self.segments)


def _attend_sets(q: Tensor, k: Tensor, v: Tensor, sets: SetIndex, scale: float, keys: SetIndex | None = None) -> Tensor:
    """Attention of each set's queries on its own keys: ``(H, sum n, dk)`` stacks -> ``(H, sum n, dv)``.

    ``keys`` says where each set's keys lie when they are not the queries' rows (cross-
    attention: targets on their context).  A set without keys attends to nothing and
    returns 0, as ``_attend`` does for a row whose keys are all padding.  Each set runs
    through ``scaled_dot_product_attention`` without a mask (softmax with its row max
    shift: the maths of ``_attend``'s bounded shift, in another float order), so no
    score is computed for padding; the sets' sizes vary by a factor of up to 200 in g's
    training batches, where padding to the largest did 2-3x the attention's work.
    """
    keys = keys or sets
    with torch.autocast(device_type=q.device.type, enabled=False):
        q, k, v = q.float(), k.float(), v.float()
        outs = []
        qs, ks, vs = q.split(sets.sizes, 1), k.split(keys.sizes, 1), v.split(keys.sizes, 1)
        for qi, ki, vi in zip(qs, ks, vs):
            if ki.shape[1] == 0 or qi.shape[1] == 0:
                outs.append(qi.new_zeros(qi.shape[0], qi.shape[1], vi.shape[-1]))
            else:
                # (1, H, n, d): the 4-d layout takes the fused (flash) CPU kernel, a 3-d one the unfused maths
                outs.append(F.scaled_dot_product_attention(qi[None], ki[None], vi[None], scale=scale)[0])
        return outs[0] if len(outs) == 1 else torch.cat(outs, 1)


class _SelfAttentionBlock(nn.Module):
    """Multi-head self-attention + feed-forward, residual + LayerNorm after each."""

    def __init__(self, dim: int, heads: int, ff_hidden: int) -> None:
        super().__init__()
        self.heads = heads
        self.dk = dim // heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.norm1 = nn.LayerNorm(dim)
        self.ff = _mlp([dim, ff_hidden, dim])
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, h: Tensor, mask: Tensor | None) -> Tensor:
        b, n, d = h.shape
        q, k, v = self.qkv(h).view(b, n, 3, self.heads, self.dk).permute(2, 0, 3, 1, 4)
        att = _attend(q, k * self.dk**-0.5, v, mask)
        h = self.norm1(h + self.out(att.transpose(1, 2).reshape(b, n, d)))
        return self.norm2(h + self.ff(h))

    def forward_sets(self, h: Tensor, sets: SetIndex) -> Tensor:
        """``forward`` on the points of several sets stacked as rows, ``(sum n_i, dim)``: no padding.

        Every layer but the attention is row-wise, so it runs once over all the rows; the
        attention runs per set, each over its own points only.  For the real points this is
        the maths of the padded ``forward`` (a padded key has weight 0 there), in another
        float order.
        """
        n, d = h.shape
        qkv = self.qkv(h).view(n, 3, self.heads, self.dk).permute(1, 2, 0, 3)  # (3, H, sum n, dk)
        att = _attend_sets(qkv[0], qkv[1], qkv[2], sets, self.dk**-0.5)  # (H, sum n, dk)
        h = self.norm1(h + self.out(att.transpose(0, 1).reshape(n, d)))
        return self.norm2(h + self.ff(h))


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
        self.det_encoder = _mlp([x_dim + y_dim, *hidden, det_dim])
        self.det_self = _SelfAttentionBlock(det_dim, heads, ff) if self_attention else None
        self.query_mlp = _mlp([x_dim, *hidden, det_dim])  # shared by keys and queries
        self.w_q = nn.Linear(det_dim, det_dim)
        self.w_k = nn.Linear(det_dim, det_dim)
        self.w_v = nn.Linear(det_dim, det_dim)
        self.w_o = nn.Linear(det_dim, det_dim, bias=False)  # zero in -> zero out (empty context)

        # Latent path.
        self.lat_encoder = _mlp([x_dim + y_dim, *hidden, latent_dim])
        self.lat_self = _SelfAttentionBlock(latent_dim, heads, ff) if self_attention else None
        self.lat_head = _mlp([latent_dim, ff, 2 * latent_dim])

        # Decoder.
        self.decoder = _mlp([det_dim + latent_dim + x_dim, *hidden, 2 * y_dim])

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
        sigma = _SIGMA_FLOOR + (1 - _SIGMA_FLOOR) * torch.sigmoid(raw)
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
            att = _attend(q, ctx.keys, ctx.values, ctx.mask)
        else:
            blocks = [_attend(q[:, :, i : i + rows], ctx.keys, ctx.values, ctx.mask) for i in range(0, nt, rows)]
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
        return mean, _SIGMA_FLOOR + (1 - _SIGMA_FLOOR) * F.softplus(raw)

    def planning_decoder(
        self, ctx: ANPContext, z: Tensor, dtype: torch.dtype = torch.float32, out_scale: Tensor | None = None
    ) -> PlanningDecoder:
        """``decode`` against one fixed context and fixed per-row z, specialised for the planner."""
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
        sigma = _SIGMA_FLOOR + (1 - _SIGMA_FLOOR) * torch.sigmoid(raw)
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
        att = _attend_sets(q, keys, values, ts, dk**-0.5, keys=cs)  # (H, sum n_t, dv)
        r = self.w_o(att.transpose(0, 1).reshape(-1, self.det_dim))
        out = self.decoder(torch.cat([r, z.to(r.dtype), xt.to(r.dtype)], dim=-1)).float()
        mean, raw = out.chunk(2, dim=-1)
        sigma = _SIGMA_FLOOR + (1 - _SIGMA_FLOOR) * F.softplus(raw)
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


# Row blocks of the planner's cross-attention hold at most this many scores (16 MB of
# float32), which bounds memory for large batches.  Smaller, cache-sized blocks were
# measured slower: the planner's 10,000 rows x 200 keys x 2 heads (4M scores) run as one
# block, since each extra block costs three more kernel calls (~10 us each).
_BLOCK_SCORES = 2**22


def _linear_chain(seq: nn.Sequential) -> list[tuple[Tensor, Tensor | None, str]]:
    """``Linear``/``ReLU`` Sequential -> ``(weight, bias, activation)`` per Linear."""
    chain: list[tuple[Tensor, Tensor | None, str]] = []
    for mod in seq:
        if isinstance(mod, nn.Linear):
            chain.append((mod.weight.detach(), None if mod.bias is None else mod.bias.detach(), "none"))
        elif isinstance(mod, nn.ReLU):
            w, b, _ = chain[-1]
            chain[-1] = (w, b, "relu")
        else:  # pragma: no cover - _mlp builds only Linear and ReLU
            raise TypeError(f"unexpected module {mod!r}")
    return chain


class PlanningDecoder:
    """:meth:`ANP.decode` for the planner: one context, one z per row, ~100 calls per control step.

    Everything that depends only on the context or on z is done once here instead of
    at every call: the per-head keys and values get the extra columns that fold the
    softmax shift and denominator into the two attention matmuls, the weights are cast
    to the compute dtype and laid out for MKL once, and the linear maps that only feed another
    linear map are folded (``w_q`` into the query MLP's last layer, ``w_o`` into the
    decoder's first).  The decoder's first layer is split by its inputs ``[r, z, x]``:
    the z part plus the bias is one row per latent (:meth:`z_bias`, once per control
    step), so a call does no ``cat`` and no matmul over z.  In bf16 each later layer is
    one fused matmul + bias + ReLU kernel.  Float32 results equal ``decode`` to rounding.

    With ``out_scale`` the planner asks for the mean residual only, in the units
    ``out_scale`` gives (h's state-change std): the last layer keeps its mean columns
    scaled by it, and the sigma head is never computed.

    The cross-attention runs per head in a (keys x rows) layout, where both matmuls
    are cheaper for MKL than in the (rows x keys) layout (~2x for the second one), in
    row blocks that bound the score tensor; it is the same shifted-exponent computation
    as ``_attend`` (exponents <= 0; no padded keys, the fast path is for unmasked
    contexts).  Contexts with a batch or a mask fall back to :meth:`ANP.decode`.

    ``__call__(x)`` takes the ``(N, x_dim)`` rows whose z were given and returns float32
    ``(N, y_dim)`` mean and sigma (sigma None with ``out_scale``).
    """

    def __init__(
        self, model: ANP, ctx: ANPContext, z: Tensor, dtype: torch.dtype, out_scale: Tensor | None = None
    ) -> None:
        self.model, self.ctx, self.dtype = model, ctx, dtype
        if z.dim() == 3:
            if z.shape[0] != 1:
                raise ValueError("planning_decoder takes z for one batch of rows: (1, N, latent) or (N, latent)")
            z = z[0]
        self.rows = z.shape[0]
        self.generic = ctx.batch_size != 1 or ctx.mask is not None
        self.out_scale = out_scale
        if self.generic:
            self.z = z
            return
        device = z.device
        fused = fused_linear_available(dtype, device)
        heads = model.heads
        with torch.no_grad():
            query = _linear_chain(model.query_mlp)
            wq, bq = model.w_q.weight.detach(), model.w_q.bias.detach()
            w, b, act = query[-1]  # w_q(W x + b) = (Wq W) x + (Wq b + bq): one layer fewer
            assert act == "none", "the query MLP ends in a linear layer"
            query[-1] = (wq @ w, wq @ b + bq if b is not None else bq, act)
            dec = _linear_chain(model.decoder)
            w, b, act = dec[0]
            assert act == "relu" and b is not None, "the decoder starts with Linear + ReLU"
            d, lat = model.det_dim, model.latent_dim
            w_att = w[:, :d] @ model.w_o.weight.detach()  # L1 on [w_o att, z, x] = L1' on [att, z, x]
            self.dec0_att = w_att.t().contiguous().to(dtype)  # (H * dv, hidden)
            self.dec0_z = w[:, d : d + lat].t().contiguous().to(dtype)
            self.dec0_x = w[:, d + lat :].t().contiguous().to(dtype)
            self.dec0_b = b.to(dtype)
            if out_scale is not None:  # mean columns only, in out_scale's units
                w, b, act = dec[-1]
                y = model.y_dim
                dec[-1] = (w[:y] * out_scale.to(w)[:, None], None if b is None else b[:y] * out_scale.to(b), act)
            self.query = self._cast(query, fused)
            self.dec = self._cast(dec[1:], fused)
            self.z = z.to(dtype)
            if not ctx.empty:
                k, v = ctx.keys[0].float(), ctx.values[0].float()  # (H, Nc, dk)
                ones = k.new_ones(heads, k.shape[1], 1)
                self.keys_aug = torch.cat([k, ones], -1).contiguous()  # (H, Nc, dk + 1)
                self.values_aug_t = torch.cat([v, ones], -1).transpose(1, 2).contiguous()  # (H, dv + 1, Nc)
                self.key_norm_max = k.norm(dim=-1).amax(-1)  # (H,)
                self.block = max(1, _BLOCK_SCORES // (heads * k.shape[1]))

    def _cast(self, chain, fused: bool) -> list[tuple[Tensor, Tensor | None, str, bool]]:
        """(out, in) weights -> the compute dtype: (out, in) for the fused kernel, else an (in, out) view for ``addmm``.

        The view keeps the (out, in) memory: MKL's transposed-B path is 2-3x faster for the
        narrow last layers (out = 4 or 8) and no slower for the square ones.
        """
        out = []
        for w, b, act in chain:
            if fused:
                out.append((w.to(self.dtype).contiguous(), None if b is None else b.float().contiguous(), act, True))
            else:
                # a copy (not a view of the live weights), so the snapshot never follows later training
                out.append((w.to(self.dtype, copy=True).contiguous().t(), None if b is None else b.to(self.dtype), act, False))
        return out

    @staticmethod
    def _run(x: Tensor, chain) -> Tensor:
        for w, b, act, fused in chain:
            if fused:
                x = linear_act(x, w, b, act, True)
                continue
            x = torch.addmm(b, x, w) if b is not None else x @ w
            if act == "relu":
                x.relu_()
        return x

    def z_bias(self, z: Tensor) -> Tensor:
        """The decoder's first layer on the latents alone, plus its bias: ``(N, hidden)`` for ``(N, latent)`` z."""
        return torch.addmm(self.dec0_b, z.to(self.dtype), self.dec0_z)

    def queries(self, x: Tensor) -> Tensor:
        """Compute-dtype rows -> float32 ``(N, H * dk)`` attention queries (query MLP, ``w_q``)."""
        return self._run(x, self.query).float()

    def attend(self, q: Tensor) -> Tensor:
        """Float32 ``(N, H * dk)`` queries -> float32 ``(N, H * dv)`` attention outputs."""
        model, n = self.model, q.shape[0]
        heads, dk = model.heads, model.dk
        qh = q.view(n, heads, dk)
        # off the CPU, reading the bound back would stall the device once per horizon step
        # (a host sync inside the rollout loop), and a compiled step cannot read it at all, so
        # both take torch's softmax, which shifts by the row max on the device
        if q.device.type != "cpu" or torch.compiler.is_compiling():
            return self.attend_softmax(qh)
        c = qh.norm(dim=-1) * self.key_norm_max  # Cauchy-Schwarz bound per row and head
        if float(c.max()) > _SHIFT_BOUND:  # rare: max-shifted softmax, as in _attend
            att = _attend(qh.transpose(0, 1)[None], self.ctx.keys, self.ctx.values, None)[0]
            return att.transpose(0, 1).reshape(n, -1)
        qa = q.new_empty(heads, dk + 1, n)  # (H, dk + 1, N): [q ; -c] per head, rows along the last axis
        qa[:, :dk] = qh.permute(1, 2, 0)
        qa[:, dk] = c.t().neg()
        outs = []
        for i in range(0, n, self.block):
            w = torch.bmm(self.keys_aug, qa[:, :, i : i + self.block]).exp_()  # (H, Nc, b), every exponent <= 0
            outs.append(torch.bmm(self.values_aug_t, w))  # (H, dv + 1, b): numerators and the denominator
        out = outs[0] if len(outs) == 1 else torch.cat(outs, 2)
        att = out[:, :dk] / out[:, dk:].clamp_min(1e-30)  # (H, dv, N)
        return att.permute(2, 0, 1).reshape(n, heads * dk)

    def attend_softmax(self, qh: Tensor) -> Tensor:
        """``(N, H, dk)`` queries -> ``(N, H * dv)`` through ``torch.softmax``: no value read back to the host."""
        keys, values = self.ctx.keys[0].float(), self.ctx.values[0].float()  # (H, Nc, dk)
        w = torch.softmax(torch.matmul(qh.transpose(0, 1), keys.transpose(-1, -2)), -1)  # (H, N, Nc)
        return torch.matmul(w, values).transpose(0, 1).reshape(qh.shape[0], -1)

    def head(
        self, att: Tensor, x: Tensor, z: Tensor | None = None, zb: Tensor | None = None
    ) -> tuple[Tensor, Tensor | None]:
        """Attention outputs and compute-dtype rows -> float32 mean and sigma (decoder MLP).

        ``zb``: the rows' :meth:`z_bias` (a caller that reuses latents computes it once), else
        it is computed from ``z`` (default: the rows' z given at construction).
        """
        if zb is None:
            zb = self.z_bias(self.z if z is None else z)
        h = torch.addmm(zb, x, self.dec0_x)
        h.addmm_(att.to(self.dtype), self.dec0_att).relu_()
        out = self._run(h, self.dec)
        if self.out_scale is not None:
            return out.float(), None
        mean, raw = split_last(out, 2)
        return mean, F.softplus(raw).mul_(1 - _SIGMA_FLOOR).add_(_SIGMA_FLOOR)

    def attention(self, xd: Tensor) -> Tensor:
        """Compute-dtype rows -> their cross-attention outputs (zeros for an empty context)."""
        if self.ctx.empty:
            return xd.new_zeros(xd.shape[0], self.model.det_dim, dtype=torch.float32)
        return self.attend(self.queries(xd))

    @torch.no_grad()
    def __call__(self, x: Tensor, z: Tensor | None = None, zb: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """``z`` (or its :meth:`z_bias` ``zb``): one latent per row, overriding the rows' z given at construction."""
        if z is None and zb is None and x.shape[0] != self.rows:
            raise ValueError(f"expected {self.rows} rows, got {x.shape[0]}")
        if self.generic:
            if zb is not None:
                raise ValueError("a batched or masked context decodes through ANP.decode: pass z, not zb")
            zz = self.z if z is None else z
            mean, sigma = self.model.decode(self.ctx, x[None], zz[None])
            if self.out_scale is not None:
                return mean[0] * self.out_scale, None
            return mean[0], sigma[0]
        xd = x.to(self.dtype)
        return self.head(self.attention(xd), xd, z, zb)
