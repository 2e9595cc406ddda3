"""The paper's augmented objective (Eq. 5) and its CVaR risk measure.

Kept apart from the optimiser so tests can check the maths on hand-made numbers, and
so every model-based method (CASRL, its ablations, PETS, MAML) scores candidates the
same way: only the rollouts that feed it differ.
"""

from __future__ import annotations

import math

import torch


def cvar(values: torch.Tensor, alpha: float) -> torch.Tensor:
    """CVaR_alpha along the last axis: the mean of the worst ``ceil(alpha * n)`` values.

    ``alpha = 1`` is the plain mean (risk-neutral); small alpha is risk-averse.  Uses the
    lower tail because higher returns are better.
    """
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"cvar alpha must be in (0, 1], got {alpha}")
    n = values.shape[-1]
    k = max(1, math.ceil(alpha * n - 1e-9))
    if k >= n:
        return values.mean(-1)
    worst = torch.topk(values, k, dim=-1, largest=False, sorted=False).values
    return worst.mean(-1)


def constraint_penalty(
    unsafe: torch.Tensor | None,
    delta: float,
    particle_dim: int = 1,
) -> torch.Tensor | None:
    """Indicator 1(Pr(s_t unsafe) > delta) per candidate and step.

    ``unsafe`` is boolean ``(pop, particles, horizon)``; Pr is the particle fraction.
    """
    if unsafe is None:
        return None
    prob = unsafe.float().mean(particle_dim)
    return (prob > delta).float()


def augmented_return(
    rewards: torch.Tensor,
    lam: float,
    delta: float,
    unsafe_learned: torch.Tensor | None = None,
    unsafe_prior: torch.Tensor | None = None,
    action_oob: torch.Tensor | None = None,
) -> torch.Tensor:
    """R-bar(A) per particle: ``(pop, particles)``.

    rewards: ``(pop, particles, horizon)``; unsafe_*: boolean, same shape; action_oob:
    boolean ``(pop, horizon)``.  The penalty terms depend on the candidate only (they are
    probabilities over particles), so they shift every particle of a candidate equally
    and CVaR over particles keeps the lambda ordering intact.
    """
    total = rewards.sum(-1)
    penalty = torch.zeros(rewards.shape[0], rewards.shape[-1], dtype=rewards.dtype, device=rewards.device)
    for term in (constraint_penalty(unsafe_learned, delta), constraint_penalty(unsafe_prior, delta)):
        if term is not None:
            penalty = penalty + term
    if action_oob is not None:
        penalty = penalty + action_oob.float()
    return total - lam * penalty.sum(-1, keepdim=True)


def default_lambda(max_abs_reward: float, horizon: int, margin: float = 1.0) -> float:
    """lambda >= max|r| * tau, so one predicted violation outweighs any reward gain."""
    return float(max_abs_reward * horizon * (1.0 + margin))
