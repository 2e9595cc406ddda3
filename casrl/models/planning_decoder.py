"""``g``'s decoder specialised for the planner: one context, one z per row, ~100 calls per control step.

Everything that depends only on the context or on z is computed once when the planner
builds it (``ANP.planning_decoder``), so the hot path is a few fused matmuls; its float32
results equal ``ANP.decode`` to rounding (``tests/test_hot_path.py``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from casrl.models.anp import ANP, SIGMA_FLOOR, ANPContext
from casrl.models.attention import SHIFT_BOUND, attend
from casrl.models.ensemble import fused_linear_available, linear_act, split_last

__all__ = ["PlanningDecoder"]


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
        else:  # pragma: no cover - the ANP builds its MLPs with ReLU only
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
    as ``attend`` (exponents <= 0; no padded keys, the fast path is for unmasked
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
        if float(c.max()) > SHIFT_BOUND:  # rare: max-shifted softmax, as in attend
            att = attend(qh.transpose(0, 1)[None], self.ctx.keys, self.ctx.values, None)[0]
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
        return mean, F.softplus(raw).mul_(1 - SIGMA_FLOOR).add_(SIGMA_FLOOR)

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
