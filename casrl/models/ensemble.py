"""Probabilistic ensemble of Gaussian MLPs (Chua et al. 2018): the prior model h and PETS.

Members are stacked into ``(E, in, out)`` weight tensors so the whole ensemble is one
``baddbmm`` per layer: the planner pushes ``E x rows`` through it without a Python loop
over members.  Each member predicts a diagonal Gaussian over the *standardised state
change*; bootstrapped minibatches give the members their diversity (epistemic
uncertainty), the predicted variance carries the aleatoric part.

The planner does not call the module itself: :class:`PlanningEnsemble` snapshots the
weights once per control step in the compute dtype (bf16 on AMX CPUs), see there.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from casrl.models.holdout import stable_holdout
from casrl.models.normalizer import Normalizer

_FUSED_ACT = {"relu": "relu", "silu": "swish", "none": "none"}


def fused_linear_available(dtype: torch.dtype, device: torch.device) -> bool:
    """oneDNN's matmul + bias + activation in one kernel, for bf16 on CPUs that support it.

    In eager PyTorch a bf16 ``Linear`` followed by an activation costs two extra passes
    over the output (bias, activation) that take as long as the AMX matmul itself; the
    fused kernel applies both to the fp32 accumulator before the single bf16 rounding.
    """
    return (
        device.type == "cpu"
        and dtype == torch.bfloat16
        and torch.backends.mkldnn.is_available()
        and hasattr(torch.ops.mkldnn, "_linear_pointwise")
        and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    )


def split_last(x: torch.Tensor, parts: int) -> torch.Tensor:
    """``(..., parts * k)`` -> contiguous float32 ``(parts, ..., k)`` in one copy."""
    k = x.shape[-1] // parts
    x = x.float()  # cast while contiguous: a strided bf16 -> fp32 copy is ~5x slower
    view = x.view(*x.shape[:-1], parts, k).movedim(-2, 0)
    return torch.empty(view.shape, dtype=torch.float32, device=x.device).copy_(view)


def linear_act(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, act: str, fused: bool) -> torch.Tensor:
    """``act(x @ weight.T + bias)`` for 2-D ``x``; ``act`` in relu / silu / none.

    ``fused=False`` is exactly ``nn.Linear`` followed by the in-place activation.
    """
    if fused:
        return torch.ops.mkldnn._linear_pointwise(x, weight, bias, _FUSED_ACT[act], [], "")
    y = F.linear(x, weight, bias)
    if act == "relu":
        y.relu_()
    elif act == "silu":
        F.silu(y, inplace=True)
    return y


class EnsembleLinear(nn.Module):
    def __init__(self, members: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_dim)
        self.weight = nn.Parameter(torch.empty(members, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.zeros(members, 1, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


@dataclass
class FitReport:
    train_nll: float
    holdout_nll: float
    holdout_mse: float
    epochs: int
    holdout_idx: torch.Tensor | None = None  # rows of the inputs held out (diagnostics by region)


def gaussian_nll(mean: torch.Tensor, logvar: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-element Gaussian negative log-likelihood, constant included."""
    return 0.5 * (logvar + (target - mean) ** 2 * torch.exp(-logvar) + math.log(2 * math.pi))


class GaussianEnsemble(nn.Module):
    """``E`` Gaussian MLPs mapping model inputs to a Gaussian over targets.

    Inputs and targets are raw (unnormalised) tensors at the public methods; the
    planner's hot path uses :meth:`forward_normalized` to skip re-checking shapes.
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        members: int = 5,
        hidden: Sequence[int] = (200, 200, 200),
        activation: str = "silu",
        input_std_floor: float | None = None,
        delta_std_floor: float | None = None,
    ) -> None:
        super().__init__()
        self.in_dim, self.out_dim, self.members = in_dim, out_dim, members
        dims = [in_dim, *hidden]
        self.layers = nn.ModuleList(EnsembleLinear(members, a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.head = EnsembleLinear(members, dims[-1], 2 * out_dim)
        self.act = {"silu": F.silu, "relu": F.relu, "tanh": torch.tanh}[activation]
        # soft log-variance bounds (PETS): learned, keep predicted variances in a sane range
        self.max_logvar = nn.Parameter(torch.full((out_dim,), 0.5))
        self.min_logvar = nn.Parameter(torch.full((out_dim,), -10.0))
        self.in_norm = Normalizer(in_dim, std_floor=input_std_floor)
        self.out_norm = Normalizer(out_dim, std_floor=delta_std_floor)

    # ---- forward -----------------------------------------------------------------
    def forward_normalized(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x``: ``(E, N, in)`` standardised -> standardised mean and log-variance."""
        h = x
        for layer in self.layers:
            h = self.act(layer(h))
        out = self.head(h).float()
        mean, logvar = out[..., : self.out_dim], out[..., self.out_dim :]
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar

    def planning_view(self, dtype: torch.dtype = torch.float32, deltas_only: bool = False) -> PlanningEnsemble:
        """A frozen copy of the weights in ``dtype`` for the planner's hot path (see :class:`PlanningEnsemble`)."""
        return PlanningEnsemble(self, dtype, deltas_only)

    def predict(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw ``(E, N, in)`` (or ``(N, in)``, shared by all members) -> raw mean, variance."""
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.members, -1, -1)
        mean, logvar = self.forward_normalized(self.in_norm.normalize(x))
        return self.out_norm.denormalize(mean), torch.exp(logvar) * self.out_norm.std**2

    # ---- training ----------------------------------------------------------------
    def fit(
        self,
        inputs: torch.Tensor,
        targets: torch.Tensor,
        optimizer: torch.optim.Optimizer,
        epochs: int,
        batch_size: int = 256,
        holdout_ratio: float = 0.1,
        generator: torch.Generator | None = None,
        max_grad_steps: int | None = None,
        patience: int | None = None,
        fixed_split: bool = False,
    ) -> FitReport:
        """Bootstrapped Gaussian-NLL training on all data so far.

        Normalisers are refitted on the training split each call (the data grows), and
        a held-out split reports generalisation, which tests, logs and early stopping use.
        The weights carry over between calls, so only a ``fixed_split`` (one label per
        transition for the whole run) keeps the holdout unseen by every earlier fit.
        """
        n = inputs.shape[0]
        if fixed_split:
            held = stable_holdout(inputs, holdout_ratio) if n >= 20 else torch.zeros(n, dtype=torch.bool)
            hold, train = held.nonzero().squeeze(1), (~held).nonzero().squeeze(1)
            n_hold = int(hold.numel())
        else:
            perm = torch.randperm(n, generator=generator)
            n_hold = int(n * holdout_ratio) if n >= 20 else 0
            hold, train = perm[:n_hold], perm[n_hold:]
        x_tr, y_tr = inputs[train], targets[train]
        self.in_norm.fit(x_tr)
        self.out_norm.fit(y_tr)
        xn, yn = self.in_norm.normalize(x_tr), self.out_norm.normalize(y_tr)
        n_tr = xn.shape[0]
        # one bootstrap resample per member, fixed for this fit call
        boot = torch.randint(n_tr, (self.members, n_tr), generator=generator)
        steps, last = 0, float("nan")
        best_nll, best_state, stale, done_epochs = float("inf"), None, 0, 0
        for _ in range(epochs):
            done_epochs += 1
            order = boot[:, torch.randperm(n_tr, generator=generator)]
            for start in range(0, n_tr, batch_size):
                idx = order[:, start : start + batch_size]
                mean, logvar = self.forward_normalized(xn[idx])
                loss = gaussian_nll(mean, logvar, yn[idx]).mean()
                loss = loss + 0.01 * (self.max_logvar.sum() - self.min_logvar.sum()) / self.out_dim
                if not torch.isfinite(loss):
                    raise FloatingPointError("ensemble loss is not finite")
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                last = float(loss.detach())
                steps += 1
                if max_grad_steps is not None and steps >= max_grad_steps:
                    break
            if patience is not None and n_hold:
                nll = self.evaluate(inputs[hold], targets[hold])[0]
                if nll < best_nll - 1e-4:
                    best_nll, stale = nll, 0
                    best_state = {k: v.detach().clone() for k, v in self.state_dict().items()}
                else:
                    stale += 1
                if stale >= patience:
                    break
            if max_grad_steps is not None and steps >= max_grad_steps:
                break
        if best_state is not None:
            self.load_state_dict(best_state)  # early stopping keeps the best holdout weights
        hold_nll, hold_mse = self.evaluate(inputs[hold], targets[hold]) if n_hold else (float("nan"),) * 2
        return FitReport(train_nll=last, holdout_nll=hold_nll, holdout_mse=hold_mse, epochs=done_epochs, holdout_idx=hold)

    @torch.no_grad()
    def evaluate(self, inputs: torch.Tensor, targets: torch.Tensor) -> tuple[float, float]:
        """Mean per-dimension NLL (standardised units) and MSE (raw units) of the ensemble mean."""
        if inputs.shape[0] == 0:
            return float("nan"), float("nan")
        xn = self.in_norm.normalize(inputs).unsqueeze(0).expand(self.members, -1, -1)
        mean, logvar = self.forward_normalized(xn)
        yn = self.out_norm.normalize(targets)
        nll = gaussian_nll(mean, logvar, yn.unsqueeze(0)).mean().item()
        mse = ((self.out_norm.denormalize(mean.mean(0)) - targets) ** 2).mean().item()
        return nll, mse


class PlanningEnsemble:
    """The ensemble's forward pass, specialised once per control step for ~100 planner calls.

    Weights are cast to the compute dtype once (autocast would cast them again at every
    call), activations stay in that dtype through the hidden layers, and only the
    ``2 * out`` head outputs come back to float32 for the log-variance bounds.  In
    float32 this is the op sequence of :meth:`GaussianEnsemble.forward_normalized`
    (``baddbmm`` + activation) on weights laid out for MKL's faster kernels, so results
    are equal to rounding (last bits); in bf16 on CPU each member
    is one fused oneDNN matmul + bias + activation per layer.  The snapshot does not
    follow later training: build a new one after the weights change.
    """

    def __init__(self, model: GaussianEnsemble, dtype: torch.dtype, deltas_only: bool = False) -> None:
        self.members, self.out_dim, self.dtype = model.members, model.out_dim, dtype
        #: a planner that never samples h's noise needs only the means: the head then keeps only its mean
        #: columns, with the output de-standardisation folded into them (:meth:`deltas`)
        self.deltas_only = deltas_only
        act_fn = model.act
        self.act = {F.silu: "silu", F.relu: "relu"}.get(act_fn, None)  # type: ignore[arg-type]
        self._act_fn = act_fn
        device = model.head.weight.device
        self.fused = fused_linear_available(dtype, device) and self.act is not None
        with torch.no_grad():
            head_w, head_b = model.head.weight.detach(), model.head.bias.detach()  # (E, H, 2D), (E, 1, 2D)
            if deltas_only:  # delta = mean * std + mu = h @ (W * std) + (b * std + mu)
                d, norm = self.out_dim, model.out_norm
                head_w = head_w[..., :d] * norm.std
                head_b = head_b[..., :d] * norm.std + norm.mean
            pairs = [(lin.weight.detach(), lin.bias.detach()) for lin in model.layers] + [(head_w, head_b)]
            if self.fused:
                # per member (out, in) weights; fp32 biases are added to the fp32 accumulator
                self.per_member = [
                    [(w[e].t().contiguous().to(dtype), b[e, 0].float().contiguous()) for w, b in pairs]
                    for e in range(self.members)
                ]
            else:
                # (E, in, out) views of (E, out, in) memory: MKL's transposed-B path is 2-3x faster for
                # the narrow head (out = 4 or 8) and no slower for the square layers (docs/results.md)
                self.stacked = [(w.to(dtype).transpose(1, 2).clone(memory_format=torch.contiguous_format).transpose(1, 2),
                                 b.to(dtype, copy=True).contiguous()) for w, b in pairs]
            self.max_logvar = model.max_logvar.detach().clone()
            self.min_logvar = model.min_logvar.detach().clone()

    def _outputs(self, x: torch.Tensor) -> torch.Tensor:
        """The head's raw outputs for ``(E, N, in)`` standardised rows, in the compute dtype."""
        if self.fused:
            outs = []
            for layers, xe in zip(self.per_member, x.to(self.dtype).unbind(0)):
                h = xe
                for w, b in layers[:-1]:
                    h = linear_act(h, w, b, self.act, True)  # type: ignore[arg-type]
                outs.append(linear_act(h, *layers[-1], "none", True))
            return torch.stack(outs)
        h = x.to(self.dtype)
        for w, b in self.stacked[:-1]:
            h = torch.baddbmm(b, h, w)
            if self.act == "silu":
                F.silu(h, inplace=True)
            elif self.act == "relu":
                h.relu_()
            else:
                h = self._act_fn(h)
        w, b = self.stacked[-1]
        return torch.baddbmm(b, h, w)

    def deltas(self, x: torch.Tensor) -> torch.Tensor:
        """``(E, N, in)`` standardised rows -> float32 raw state changes (each member's mean); ``deltas_only`` views."""
        if not self.deltas_only:
            raise RuntimeError("this planning view keeps the log-variance head: build it with deltas_only=True")
        return self._outputs(x).float()

    def __call__(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x``: ``(E, N, in)`` standardised (any float dtype) -> float32 standardised mean, log-variance."""
        if self.deltas_only:
            raise RuntimeError("a deltas_only planning view has no log-variance: call deltas()")
        return self.bound_logvar(self._outputs(x))

    def bound_logvar(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # one copy into two contiguous halves: elementwise ops on (..., 4)-wide slices of
        # an (..., 8) tensor run ~10x slower than on contiguous tensors
        halves = split_last(out, 2)
        mean, logvar = halves[0], halves[1]
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar
