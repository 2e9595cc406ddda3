"""A meta-learned dynamics MLP used functionally (GrBAL, Nagabandi et al. 2018).

The network's parameters are handled as a plain dict so that "the model adapted to
this episode" is just another dict: one SGD step ``theta' = theta - lr * grad L`` on
the last M transitions, computed with :func:`torch.func.grad`.  :func:`torch.func.vmap`
runs that step for a whole meta-batch of tasks (or every time step of an episode) at
once, and because ``grad`` composes with ordinary autograd, the meta-loss on the
adapted parameters back-propagates through the inner step to theta (second-order MAML).

Everything here works in standardised units: inputs ``features(s) ++ a`` and targets
``s' - s`` are scaled by the normalisers this module carries, so one inner learning
rate suits every state dimension.  Windows come with a boolean mask so that a shorter
context (the first steps of an episode) is the same computation with padded rows; an
all-False mask gives a zero gradient, i.e. the meta-parameters themselves.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torch.func import functional_call, grad, vmap

from casrl.models.mlp import mlp
from casrl.models.normalizer import Normalizer

__all__ = ["MetaDynamics", "Params", "sample_task_windows"]

Params = dict[str, Tensor]



class MetaDynamics(nn.Module):
    """MLP ``(in_dim) -> (out_dim)`` on standardised inputs and targets.

    ``self.net`` owns the meta-parameters; every computation goes through
    :meth:`apply` with an explicit parameter dict, so the same code evaluates the
    meta-parameters, one adapted copy, or a batch of adapted copies under ``vmap``.
    """

    def __init__(self, in_dim: int, out_dim: int, hidden: Sequence[int] = (128, 128), activation: str = "silu") -> None:
        super().__init__()
        self.net = mlp(in_dim, out_dim, hidden, activation)
        self.in_dim, self.out_dim = in_dim, out_dim
        self.in_norm = Normalizer(in_dim)
        self.out_norm = Normalizer(out_dim)

    # ---- parameters ------------------------------------------------------------
    def params(self) -> Params:
        """The meta-parameters (live tensors: a loss on them trains the network)."""
        return dict(self.net.named_parameters())

    def detached_params(self) -> Params:
        return {k: v.detach() for k, v in self.net.named_parameters()}

    # ---- forward ---------------------------------------------------------------
    def apply(self, params: Params, xn: Tensor) -> Tensor:
        """Standardised prediction for standardised inputs ``(..., in_dim)``."""
        return functional_call(self.net, params, (xn,))

    def loss(self, params: Params, xn: Tensor, yn: Tensor, mask: Tensor | None = None) -> Tensor:
        """Mean squared error over rows (masked rows ignored) and output dimensions."""
        err = ((self.apply(params, xn) - yn) ** 2).mean(-1)
        if mask is None:
            return err.mean()
        w = mask.to(err.dtype)
        return (err * w).sum() / w.sum().clamp_min(1.0)

    # ---- adaptation ------------------------------------------------------------
    def adapt(self, params: Params, xn: Tensor, yn: Tensor, mask: Tensor | None, lr: float) -> Params:
        """One plain SGD step on the window's MSE (differentiable w.r.t. ``params``)."""
        g = grad(self.loss)(params, xn, yn, mask)
        return {k: params[k] - lr * g[k] for k in params}

    def adapt_many(
        self, params: Params, xn: Tensor, yn: Tensor, mask: Tensor, lr: float, chunk: int | None = None
    ) -> Params:
        """``(B, M, .)`` windows -> a batch of adapted parameter dicts (leading dim B)."""
        return vmap(lambda x, y, m: self.adapt(params, x, y, m, lr), chunk_size=chunk)(xn, yn, mask)

    def apply_many(self, batched: Params, xn: Tensor) -> Tensor:
        """Row ``b`` of ``xn`` ``(B, ..., in)`` through the ``b``-th adapted copy."""
        return vmap(self.apply)(batched, xn)

    def meta_loss(
        self, params: Params, xi: Tensor, yi: Tensor, xo: Tensor, yo: Tensor, lr: float
    ) -> tuple[Tensor, Tensor]:
        """MAML objective over a meta-batch of ``(B, M, .)`` inner/outer windows.

        Returns the mean post-adaptation loss on the outer windows (the objective,
        differentiable w.r.t. ``params`` through the inner step) and, detached, the
        loss of the unadapted parameters on the same windows (a diagnostic: the gap
        is what adaptation buys).
        """

        def task_loss(x_in: Tensor, y_in: Tensor, x_out: Tensor, y_out: Tensor) -> Tensor:
            return self.loss(self.adapt(params, x_in, y_in, None, lr), x_out, y_out)

        adapted = vmap(task_loss)(xi, yi, xo, yo).mean()
        with torch.no_grad():
            plain = self.loss({k: v.detach() for k, v in params.items()}, xo, yo)
        return adapted, plain


def sample_task_windows(
    tasks: Sequence[tuple[Tensor, Tensor]], window: int, batch: int, generator: torch.Generator
) -> tuple[Tensor, Tensor, Tensor, Tensor] | None:
    """A meta-batch of (inner, outer) windows: ``window`` consecutive transitions of one
    task for the inner step and the ``window`` that follow them for the meta-loss.

    ``tasks`` are time-ordered ``(x, y)`` per task (episode).  Tasks shorter than two
    windows shrink the window for the whole batch to half the shortest one, so short
    smoke episodes still meta-train; ``None`` when no task has two transitions.
    """
    usable = [t for t in tasks if t[0].shape[0] >= 2]
    if not usable:
        return None
    k = min(window, min(t[0].shape[0] for t in usable) // 2)
    picks = torch.randint(len(usable), (batch,), generator=generator).tolist()
    xi, yi, xo, yo = [], [], [], []
    for i in picks:
        x, y = usable[i]
        start = int(torch.randint(x.shape[0] - 2 * k + 1, (1,), generator=generator))
        xi.append(x[start : start + k]), yi.append(y[start : start + k])
        xo.append(x[start + k : start + 2 * k]), yo.append(y[start + k : start + 2 * k])
    return torch.stack(xi), torch.stack(yi), torch.stack(xo), torch.stack(yo)
