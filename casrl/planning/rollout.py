"""Uncertainty-aware trajectory sampling (the paper's Alg. 1) as one batched tensor program.

Particles live in an ``(E, pop * P/E, D)`` layout: member ``e`` of the ensemble owns a
contiguous block of rows, so a step of an ``E``-member ensemble over every candidate
and particle is one ``baddbmm`` per layer, and the learned rollout (h + g) and the
prior-only rollout (h alone) go through h together as one ``(E, 2M, in)`` batch.  The
only Python loop is over horizon steps.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch

from casrl.envs.task import TaskSpec


class StepFn(Protocol):
    """One model step for every row.

    ``learned``/``prior``: ``(E, M, D)`` states, ``act``: ``(E, M, A)``; returns the next
    learned states and, when ``prior`` is given, the next prior-only states.
    """

    def __call__(
        self, learned: torch.Tensor, prior: torch.Tensor | None, act: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]: ...


@dataclass
class Rollout:
    rewards: torch.Tensor  # (pop, P, H)
    unsafe: torch.Tensor  # (pop, P, H) bool, learned-model states
    prior_unsafe: torch.Tensor | None  # (pop, P, H) bool, prior-only states
    final: torch.Tensor  # (pop, P, D) learned states at the horizon (tests, diagnostics)


class ParticleLayout:
    """Maps between the ensemble layout ``(E, M, ...)`` and the candidate layout ``(pop, P, ...)``."""

    def __init__(self, pop: int, particles: int, members: int) -> None:
        if particles % members:
            raise ValueError(f"particles ({particles}) must be a multiple of the ensemble size ({members})")
        self.pop, self.particles, self.members = pop, particles, members
        self.per = particles // members
        self.rows = pop * self.per  # M

    def to_candidates(self, x: torch.Tensor) -> torch.Tensor:
        """``(E, M, *rest)`` -> ``(pop, P, *rest)``; particle p = e * per + j."""
        rest = x.shape[2:]
        x = x.reshape(self.members, self.pop, self.per, *rest).transpose(0, 1)
        return x.reshape(self.pop, self.particles, *rest)

    def to_members(self, x: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`to_candidates`."""
        rest = x.shape[2:]
        x = x.reshape(self.pop, self.members, self.per, *rest).transpose(0, 1)
        return x.reshape(self.members, self.rows, *rest)

    def broadcast_candidates(self, per_candidate: torch.Tensor) -> torch.Tensor:
        """``(pop, *rest)`` -> ``(E, M, *rest)``: every particle of a candidate gets its value."""
        rest = per_candidate.shape[1:]
        x = per_candidate[None, :, None].expand(self.members, self.pop, self.per, *rest)
        return x.reshape(self.members, self.rows, *rest)


def sample_trajectories(
    obs0: torch.Tensor,
    actions: torch.Tensor,
    task: TaskSpec,
    step: StepFn,
    layout: ParticleLayout,
    with_prior: bool,
    shuffle_each_step: bool = False,
    generator: torch.Generator | None = None,
) -> Rollout:
    """Roll every candidate's ``P`` particles ``H`` steps through ``step``.

    ``shuffle_each_step`` re-assigns particles to ensemble members at every step (PETS'
    TS-1); without it each particle keeps its member for the whole horizon (TS-inf), which
    is also what holds CASRL's per-particle latent z fixed along a trajectory.
    """
    pop, horizon, _ = actions.shape
    E, M = layout.members, layout.rows
    state = obs0.to(actions.dtype).expand(E, M, -1).contiguous()
    prior = state.clone() if with_prior else None
    rewards = torch.empty(horizon, E, M, device=actions.device)
    unsafe = torch.empty(horizon, E, M, dtype=torch.bool, device=actions.device)
    prior_unsafe = torch.empty(horizon, E, M, dtype=torch.bool, device=actions.device) if with_prior else None
    for t in range(horizon):
        act = layout.broadcast_candidates(actions[:, t])
        if shuffle_each_step:
            perm = torch.randperm(layout.particles, generator=generator, device=actions.device)
            state = layout.to_members(layout.to_candidates(state)[:, perm])
            if prior is not None:
                prior = layout.to_members(layout.to_candidates(prior)[:, perm])
        nxt, prior_nxt = step(state, prior, act)
        rewards[t] = task.reward(state, act, nxt)
        unsafe[t] = task.unsafe(nxt)
        if prior_unsafe is not None and prior_nxt is not None:
            prior_unsafe[t] = task.unsafe(prior_nxt)
        state, prior = nxt, prior_nxt

    def cand(x: torch.Tensor) -> torch.Tensor:  # (H, E, M) -> (pop, P, H)
        return layout.to_candidates(x.permute(1, 2, 0))

    return Rollout(
        rewards=cand(rewards),
        unsafe=cand(unsafe),
        prior_unsafe=cand(prior_unsafe) if prior_unsafe is not None else None,
        final=layout.to_candidates(state),
    )
