"""The PCPO update (Yang et al. 2020) as pure maths on flat parameter vectors.

Kept apart from the policy and the environment so the geometry can be tested on
problems with known answers: a TRPO step on the reward surrogate,

    d_R = sqrt(2 delta / (g^T F^-1 g)) F^-1 g,

then the projection of ``theta + d_R`` onto the linearised cost constraint
``c + b^T (theta' - theta) <= 0`` (``c = J_C(theta) - d``), in the metric of the KL
(``L = F``) or the Euclidean one (``L = I``):

    d = d_R - max(0, (b^T d_R + c) / (b^T L^-1 b)) L^-1 b.

After the projection ``c + b^T d = 0`` exactly whenever the TRPO step violated the
linearised constraint; a step that already satisfies it is left alone.  When the
current policy is infeasible (``c > 0``) the same formula is PCPO's recovery step.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

__all__ = [
    "LineSearchResult", "PCPOStep", "conjugate_gradient", "gae", "line_search", "pcpo_step", "project", "trpo_step",
]

_EPS = 1e-8


def conjugate_gradient(avp: Callable[[Tensor], Tensor], b: Tensor, iters: int = 10, tol: float = 1e-10) -> Tensor:
    """Approximately solve ``A x = b`` for a symmetric positive-definite ``A`` given as ``avp``."""
    x = torch.zeros_like(b)
    r = b.clone()
    p = b.clone()
    rr = torch.dot(r, r)
    for _ in range(iters):
        if rr <= tol:
            break
        ap = avp(p)
        pap = torch.dot(p, ap)
        if pap <= 0:  # not positive-definite along p (numerically): stop with what we have
            break
        alpha = rr / pap
        x = x + alpha * p
        r = r - alpha * ap
        rr_new = torch.dot(r, r)
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def trpo_step(
    g: Tensor, fvp: Callable[[Tensor], Tensor], max_kl: float, cg_iters: int = 10
) -> tuple[Tensor, Tensor, float]:
    """The natural-gradient step to the edge of the KL trust region: ``(step, F^-1 g, g^T F^-1 g)``."""
    finv_g = conjugate_gradient(fvp, g, cg_iters)
    q = float(torch.dot(finv_g, fvp(finv_g)))  # = g^T F^-1 g, as OmniSafe computes it
    q = max(q, 0.0)
    return math.sqrt(2.0 * max_kl / (q + _EPS)) * finv_g, finv_g, q


def project(step: Tensor, b: Tensor, c: float, linv_b: Tensor) -> tuple[Tensor, float]:
    """Project ``step`` onto ``{d : c + b^T d <= 0}`` in the metric ``L`` (given ``L^-1 b``).

    Returns the projected step and the multiplier (0 when no projection was needed, or
    when ``b`` is numerically zero and the constraint cannot be moved by the step).
    """
    s = float(torch.dot(b, linv_b))
    violation = float(torch.dot(b, step)) + c
    if violation <= 0.0 or s <= _EPS:
        return step, 0.0
    coef = violation / s
    return step - coef * linv_b, coef


@dataclass(frozen=True)
class PCPOStep:
    trpo: Tensor  # the unprojected TRPO step on the reward
    step: Tensor  # after the projection onto the linearised cost constraint
    coef: float  # projection multiplier; 0 = the TRPO step already satisfied the constraint
    q: float  # g^T F^-1 g
    s: float  # b^T L^-1 b


def pcpo_step(
    g: Tensor,
    b: Tensor,
    c: float,
    fvp: Callable[[Tensor], Tensor],
    max_kl: float,
    projection: Literal["kl", "l2"] = "kl",
    cg_iters: int = 10,
) -> PCPOStep:
    """One PCPO direction: ``g`` = gradient of the reward surrogate (ascent), ``b`` = gradient
    of the cost surrogate, ``c`` = current cost minus its limit (same units as ``b^T d``)."""
    d_r, _, q = trpo_step(g, fvp, max_kl, cg_iters)
    if projection == "kl":
        linv_b = conjugate_gradient(fvp, b, cg_iters)
    elif projection == "l2":
        linv_b = b
    else:
        raise ValueError(f"projection must be 'kl' or 'l2', got {projection!r}")
    d, coef = project(d_r, b, c, linv_b)
    return PCPOStep(trpo=d_r, step=d, coef=coef, q=q, s=float(torch.dot(b, linv_b)))


@dataclass(frozen=True)
class LineSearchResult:
    frac: float  # accepted fraction of the step; 0.0 = rejected, parameters unchanged
    tries: int
    reward_gain: float
    cost_change: float
    kl: float


def line_search(
    evaluate: Callable[[float], tuple[float, float, float]],
    *,
    max_kl: float,
    cost_slack: float,
    need_improvement: bool,
    steps: int = 15,
    decay: float = 0.8,
    kl_tolerance: float = 1.5,
    cost_tolerance: float = 1e-8,
) -> LineSearchResult:
    """Backtrack ``frac = 1, decay, decay^2, ...`` until the step is acceptable.

    ``evaluate(frac)`` returns the change of the reward surrogate, the change of the
    cost surrogate and the KL to the old policy at ``theta + frac * step``.  Accepted:
    everything finite, KL within ``kl_tolerance * max_kl``, the cost surrogate rising by
    at most ``cost_slack`` (OmniSafe: ``max(-c, 0)``, i.e. "stay feasible", or "do not get
    worse" while infeasible) and, if ``need_improvement``, a non-negative reward gain.
    ``cost_tolerance`` absorbs rounding: a policy sitting exactly on the constraint
    boundary (where a projected step predicts a cost change of exactly 0) must not be
    frozen by a ``+1e-17``.
    """
    frac = 1.0
    for i in range(steps):
        gain, dcost, kl = evaluate(frac)
        ok = all(math.isfinite(v) for v in (gain, dcost, kl))
        ok = ok and kl <= kl_tolerance * max_kl and dcost <= cost_slack + cost_tolerance
        ok = ok and (gain >= 0.0 or not need_improvement)
        if ok:
            return LineSearchResult(frac, i + 1, gain, dcost, kl)
        frac *= decay
    return LineSearchResult(0.0, steps, 0.0, 0.0, 0.0)


def gae(rewards: Tensor, values: Tensor, last_value: Tensor | float, gamma: float, lam: float) -> tuple[Tensor, Tensor]:
    """Generalised advantage estimates for one time-limit-truncated episode.

    The episode is cut by the time limit, not by a terminal state, so the last step
    bootstraps from the value of the final observation.  Returns ``(advantages,
    value targets = advantages + values)``.
    """
    T = rewards.shape[0]
    nxt = torch.cat([values[1:], torch.as_tensor(last_value, dtype=values.dtype, device=values.device).reshape(1)])
    deltas = rewards + gamma * nxt - values
    adv = torch.empty_like(rewards)
    running = rewards.new_zeros(())
    for t in range(T - 1, -1, -1):
        running = deltas[t] + gamma * lam * running
        adv[t] = running
    return adv, adv + values
