"""The attention ``g`` is built from: multi-head attention over padded batches and over unpadded stacks
of sets, and the self-attention block of each encoder path.

The planner calls the attention ~100 times a control step at 10,000 rows and g's training
batches hold sets whose sizes differ 200-fold, so both forms are written for their shapes
(see each docstring); ``casrl.models.anp`` assembles them into the model and
``casrl.models.planning_decoder`` reuses ``attend`` on its rare unbounded path.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from casrl.models.mlp import mlp

__all__ = ["SHIFT_BOUND", "SelfAttentionBlock", "SetIndex", "attend", "attend_sets"]


# Largest |q| * max|k| for which the score shift below is used (see ``attend``).
SHIFT_BOUND = 30.0


def attend(q: Tensor, k: Tensor, v: Tensor, key_mask: Tensor | None) -> Tensor:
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
        if float(c.max()) <= SHIFT_BOUND:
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


def attend_sets(q: Tensor, k: Tensor, v: Tensor, sets: SetIndex, scale: float, keys: SetIndex | None = None) -> Tensor:
    """Attention of each set's queries on its own keys: ``(H, sum n, dk)`` stacks -> ``(H, sum n, dv)``.

    ``keys`` says where each set's keys lie when they are not the queries' rows (cross-
    attention: targets on their context).  A set without keys attends to nothing and
    returns 0, as ``attend`` does for a row whose keys are all padding.  Each set runs
    through ``scaled_dot_product_attention`` without a mask (softmax with its row max
    shift: the maths of ``attend``'s bounded shift, in another float order), so no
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


class SelfAttentionBlock(nn.Module):
    """Multi-head self-attention + feed-forward, residual + LayerNorm after each."""

    def __init__(self, dim: int, heads: int, ff_hidden: int) -> None:
        super().__init__()
        self.heads = heads
        self.dk = dim // heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.norm1 = nn.LayerNorm(dim)
        self.ff = mlp(dim, dim, [ff_hidden], "relu")
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, h: Tensor, mask: Tensor | None) -> Tensor:
        b, n, d = h.shape
        q, k, v = self.qkv(h).view(b, n, 3, self.heads, self.dk).permute(2, 0, 3, 1, 4)
        att = attend(q, k * self.dk**-0.5, v, mask)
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
        att = attend_sets(qkv[0], qkv[1], qkv[2], sets, self.dk**-0.5)  # (H, sum n, dk)
        h = self.norm1(h + self.out(att.transpose(0, 1).reshape(n, d)))
        return self.norm2(h + self.ff(h))
