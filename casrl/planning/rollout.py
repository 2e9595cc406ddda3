"""Uncertainty-aware trajectory sampling (the paper's Alg. 1) as one batched tensor program.

Particles live in an ``(E, pop * P/E, D)`` layout: member ``e`` of the ensemble owns a
contiguous block of rows, so a step of an ``E``-member ensemble over every candidate
and particle is one ``baddbmm`` per layer, and the learned rollout (h + g) and the
prior-only rollout (h alone) go through h together as one ``(E, 2M, in)`` batch.  The
only Python loop is over horizon steps.

A :class:`JointStep` goes further: the learned and prior rows live in one ``(E, 2M, D)``
state tensor for the whole horizon (learned rows first in each member's block), and
every step's actions for every row are laid out once per rollout, so a step costs no
``cat`` of states or actions, and the unsafe test runs once over both halves.
"""

from __future__ import annotations

from collections.abc import Callable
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


class JointStep:
    """A step over learned and prior rows stacked in one tensor.

    ``fn(both, act, m)``: ``both`` is ``(E, R, D)`` with the ``m`` learned rows of each
    member first and, when a prior rollout runs, its ``m`` prior rows after them
    (``R = 2m``); ``act`` is ``(E, R, A)``; returns the next ``(E, R, D)`` states in a
    new tensor (``both`` is still read afterwards, by the reward).  The step manages its
    own precision (``handles_dtype``), so the planner does not wrap it in autocast.
    Calling it like a plain :class:`StepFn` also works (with a ``cat``).
    """

    handles_dtype = True

    def __init__(self, fn: Callable[[torch.Tensor, torch.Tensor, int], torch.Tensor]) -> None:
        self.fn = fn

    def __call__(
        self, learned: torch.Tensor, prior: torch.Tensor | None, act: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        m = learned.shape[1]
        if prior is None:
            return self.fn(learned, act, m), None
        nxt = self.fn(torch.cat([learned, prior], 1), torch.cat([act, act], 1), m)
        return nxt[:, :m], nxt[:, m:]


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
    if isinstance(step, JointStep):
        return _sample_joint(obs0, actions, task, step, layout, with_prior, shuffle_each_step, generator)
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


def _sample_joint(
    obs0: torch.Tensor,
    actions: torch.Tensor,
    task: TaskSpec,
    step: JointStep,
    layout: ParticleLayout,
    with_prior: bool,
    shuffle_each_step: bool,
    generator: torch.Generator | None,
) -> Rollout:
    """:func:`sample_trajectories` for a :class:`JointStep`: same draws, same order, same results."""
    pop, horizon, A = actions.shape
    E, M = layout.members, layout.rows
    halves = 2 if with_prior else 1
    R = halves * M
    # every step's action for every row, learned rows then prior rows: one copy per rollout
    acts = (
        actions.transpose(0, 1)[:, None, None, :, None, :]
        .expand(horizon, E, halves, pop, layout.per, A)
        .reshape(horizon, E, R, A)
    )
    state = obs0.to(actions.dtype).expand(E, R, -1).contiguous()
    rewards = torch.empty(horizon, E, M, device=actions.device)
    unsafe = torch.empty(horizon, E, R, dtype=torch.bool, device=actions.device)

    def shuffle(x: torch.Tensor, perm: torch.Tensor) -> torch.Tensor:
        return layout.to_members(layout.to_candidates(x)[:, perm])

    for t in range(horizon):
        act = acts[t]
        if shuffle_each_step:
            perm = torch.randperm(layout.particles, generator=generator, device=actions.device)
            parts = [shuffle(state[:, :M], perm)] + ([shuffle(state[:, M:], perm)] if with_prior else [])
            state = parts[0] if len(parts) == 1 else torch.cat(parts, 1)
        nxt = step.fn(state, act, M)
        rewards[t] = task.reward(state[:, :M], act[:, :M], nxt[:, :M])
        unsafe[t] = task.unsafe(nxt)
        state = nxt

    def cand(x: torch.Tensor) -> torch.Tensor:  # (H, E, M) -> (pop, P, H)
        return layout.to_candidates(x.permute(1, 2, 0))

    return Rollout(
        rewards=cand(rewards),
        unsafe=cand(unsafe[:, :, :M]),
        prior_unsafe=cand(unsafe[:, :, M:]) if with_prior else None,
        final=layout.to_candidates(state[:, :M]),
    )
