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

    def __init__(
        self,
        fn: Callable[[torch.Tensor, torch.Tensor, int], torch.Tensor],
        first: Callable[[torch.Tensor, torch.Tensor, ParticleLayout, bool], torch.Tensor] | None = None,
    ) -> None:
        self.fn = fn
        #: optional first step ``first(obs0, act0, layout, with_prior) -> (E, R, D)``: at t = 0 every row
        #: of a candidate starts from the same state with the same action, so the networks' inputs
        #: are one row per candidate; a step that knows it runs them once per candidate (and member)
        self.first = first

    def __call__(
        self, learned: torch.Tensor, prior: torch.Tensor | None, act: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        m = learned.shape[1]
        if prior is None:
            return self.fn(learned, act, m), None
        nxt = self.fn(torch.cat([learned, prior], 1), torch.cat([act, act], 1), m)
        return nxt[:, :m], nxt[:, m:]


class TrajectoryStep:
    """A model that rolls the whole horizon in one call: ``trajectory(state0, acts) -> states``.

    ``state0`` is ``(E, M, D)``, ``acts`` every step's ``(H, E, M, A)`` actions, and the
    result the ``(H + 1, E, M, D)`` states, ``state0`` first.  For deterministic models
    whose step is cheaper than a dispatch per horizon step (the oracle's true dynamics,
    one compiled loop over rows and steps); rewards, the unsafe test and everything after
    are scored exactly as for a step-by-step rollout.
    """

    handles_dtype = True

    def __init__(self, trajectory: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]) -> None:
        self.trajectory = trajectory


@dataclass
class Rollout:
    """Per-candidate results over the rollout's *distinct* rows.

    ``rewards``/``unsafe`` are ``(pop, E * learned_per, H)`` and ``prior_unsafe``
    ``(pop, E * prior_per, H)``; :meth:`ParticleLayout.expand_particles` turns them into
    the ``P`` particles they stand for.
    """

    rewards: torch.Tensor
    unsafe: torch.Tensor
    prior_unsafe: torch.Tensor | None
    final: torch.Tensor  # (pop, E * learned_per, D) learned states at the horizon (tests, diagnostics)
    learned_per: int = 0
    prior_per: int = 0


class ParticleLayout:
    """Maps between the ensemble layout ``(E, M, ...)`` and the candidate layout ``(pop, P, ...)``.

    ``P`` particles per candidate are split evenly over ``E`` members (``per = P / E``
    each).  A rollout whose rows are deterministic given their member (no aleatoric
    noise, no per-particle latent, TS-inf) has only ``E`` distinct trajectories per
    candidate: it runs with ``learned_per`` / ``prior_per`` = 1 row per member, and the
    planner counts each distinct row ``per`` times (fractions and CVaR over the ``P``
    particles are then exactly those of the duplicated rollout).  ``rows`` (``M``) is
    the learned block's rows per member, ``prior_rows`` the prior block's.
    """

    def __init__(
        self, pop: int, particles: int, members: int, learned_per: int | None = None, prior_per: int | None = None
    ) -> None:
        if particles % members:
            raise ValueError(f"particles ({particles}) must be a multiple of the ensemble size ({members})")
        self.pop, self.particles, self.members = pop, particles, members
        self.per = particles // members
        self.learned_per = learned_per or self.per
        self.prior_per = prior_per or self.per
        for k in (self.learned_per, self.prior_per):
            if self.per % k:
                raise ValueError(f"distinct rows per member ({k}) must divide particles per member ({self.per})")
        self.rows = pop * self.learned_per  # M
        self.prior_rows = pop * self.prior_per

    def with_pop(self, pop: int) -> ParticleLayout:
        """The same particle structure for another number of candidates (iCEM's populations)."""
        if pop == self.pop:
            return self
        return ParticleLayout(pop, self.particles, self.members, self.learned_per, self.prior_per)

    def to_candidates(self, x: torch.Tensor, per: int | None = None) -> torch.Tensor:
        """``(E, pop * per, *rest)`` -> ``(pop, E * per, *rest)``; particle p = e * per + j."""
        per = per or self.per
        rest = x.shape[2:]
        x = x.reshape(self.members, self.pop, per, *rest).transpose(0, 1)
        return x.reshape(self.pop, self.members * per, *rest)

    def to_members(self, x: torch.Tensor, per: int | None = None) -> torch.Tensor:
        """Inverse of :meth:`to_candidates`."""
        per = per or self.per
        rest = x.shape[2:]
        x = x.reshape(self.pop, self.members, per, *rest).transpose(0, 1)
        return x.reshape(self.members, self.pop * per, *rest)

    def broadcast_candidates(self, per_candidate: torch.Tensor, per: int | None = None) -> torch.Tensor:
        """``(pop, *rest)`` -> ``(E, pop * per, *rest)``: every particle of a candidate gets its value."""
        per = per or self.per
        rest = per_candidate.shape[1:]
        x = per_candidate[None, :, None].expand(self.members, self.pop, per, *rest)
        return x.reshape(self.members, self.pop * per, *rest)

    def expand_particles(self, x: torch.Tensor, distinct_per: int) -> torch.Tensor:
        """``(pop, E * distinct_per, ...)`` distinct rows -> ``(pop, P, ...)``, each row repeated in place."""
        rep = self.per // distinct_per
        return x if rep == 1 else x.repeat_interleave(rep, dim=1)


def start_rows(obs0: torch.Tensor, layout: ParticleLayout, pers: list[int]) -> torch.Tensor:
    """The rollout's ``(E, R, D)`` start states: one state for every row (``obs0`` is ``(D,)``), or, in
    lockstep evaluation, each candidate's own (``(pop, D)``), fanned out block by block (``pers``:
    distinct rows per member of the learned block, then of the prior block)."""
    if obs0.dim() == 1:
        rows = sum(layout.pop * k for k in pers)
        return obs0.expand(layout.members, rows, -1).contiguous()
    blocks = [layout.broadcast_candidates(obs0, k) for k in pers]
    return blocks[0].contiguous() if len(blocks) == 1 else torch.cat(blocks, 1)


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
    """Roll every candidate's particles ``H`` steps through ``step``.

    ``obs0`` is the current state ``(D,)``, or one per candidate ``(pop, D)`` (lockstep
    evaluation: several independent problems' candidates in one rollout).

    ``shuffle_each_step`` re-assigns particles to ensemble members at every step (PETS'
    TS-1); without it each particle keeps its member for the whole horizon (TS-inf), which
    is also what holds CASRL's per-particle latent z fixed along a trajectory.
    """
    layout = layout.with_pop(actions.shape[0])
    if isinstance(step, JointStep):
        return _sample_joint(obs0, actions, task, step, layout, with_prior, shuffle_each_step, generator)
    if with_prior and layout.prior_per != layout.learned_per:
        raise ValueError("a plain StepFn rolls learned and prior rows in equal blocks")
    per = layout.learned_per
    horizon = actions.shape[1]
    E, M = layout.members, layout.rows
    state = start_rows(obs0.to(actions.dtype), layout, [per])
    acts = _row_actions(actions, E, per)  # (H, E, M, A): laid out once per rollout
    if isinstance(step, TrajectoryStep):
        if with_prior or shuffle_each_step:
            raise ValueError("a TrajectoryStep rolls deterministic learned rows only (no prior block, no TS-1)")
        states = step.trajectory(state, acts)
        return _plain_rollout(task, layout, per, states, None, acts, None)
    prior = state.clone() if with_prior else None
    traj, pre, prior_traj = [state], [], []  # scored after the loop, as in _sample_joint
    for t in range(horizon):
        if shuffle_each_step:
            perm = torch.randperm(E * per, generator=generator, device=actions.device)
            state = _shuffle(layout, state, perm, per)
            if prior is not None:
                prior = _shuffle(layout, prior, perm, per)
            pre.append(state)
        state, prior = step(state, prior, acts[t])
        traj.append(state)
        if with_prior:
            prior_traj.append(prior)
    return _plain_rollout(
        task, layout, per, torch.stack(traj), torch.stack(pre) if shuffle_each_step else None, acts,
        torch.stack(prior_traj) if with_prior else None,
    )


def _plain_rollout(
    task: TaskSpec,
    layout: ParticleLayout,
    per: int,
    states: torch.Tensor,
    pre: torch.Tensor | None,
    acts: torch.Tensor,
    prior_states: torch.Tensor | None,
) -> Rollout:
    """Score a rollout's ``(H + 1, E, M, D)`` learned states (and ``(H, E, M, D)`` prior ones)."""
    rewards = _rewards(task, pre if pre is not None else states[:-1], acts, states[1:])
    unsafe = task.unsafe(states[1:])
    prior_unsafe = task.unsafe(prior_states) if prior_states is not None else None

    def cand(x: torch.Tensor) -> torch.Tensor:  # (H, E, M) -> (pop, E * per, H)
        return layout.to_candidates(x.permute(1, 2, 0), per)

    return Rollout(
        rewards=cand(rewards),
        unsafe=cand(unsafe),
        prior_unsafe=cand(prior_unsafe) if prior_unsafe is not None else None,
        final=layout.to_candidates(states[-1], per),
        learned_per=per,
        prior_per=per,
    )


def _row_actions(actions: torch.Tensor, members: int, per: int) -> torch.Tensor:
    """``(pop, H, A)`` candidate actions as ``(H, E, pop * per, A)``: every row's action at every step, one copy."""
    pop, horizon, A = actions.shape
    at = actions.transpose(0, 1)[:, None, :, None, :]  # (H, 1, pop, 1, A)
    return at.expand(horizon, members, pop, per, A).reshape(horizon, members, pop * per, A)


def _shuffle(layout: ParticleLayout, x: torch.Tensor, perm: torch.Tensor, per: int) -> torch.Tensor:
    """TS-1: the same permutation of each candidate's particles across members, for ``(E, pop * per, D)`` rows."""
    return layout.to_members(layout.to_candidates(x, per)[:, perm], per)


def _rewards(task: TaskSpec, pre: torch.Tensor, act: torch.Tensor, post: torch.Tensor) -> torch.Tensor:
    """Every horizon step's reward at once (float32), from ``(H, E, N, .)`` stacks of the rollout.

    Why after the loop, with the unsafe test likewise: both are a dozen pointwise
    operations on a few hundred elements; inside the horizon loop each costs a dispatch
    per step, over the stacked trajectory one in all.  Both are elementwise over the
    leading dimensions, so the values are the per-step ones, bit for bit.
    """
    return task.reward(pre, act, post).float()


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
    """:func:`sample_trajectories` for a :class:`JointStep`: learned rows, then prior rows, in one tensor."""
    horizon = actions.shape[1]
    E, M = layout.members, layout.rows
    lp, pp = layout.learned_per, layout.prior_per
    R = M + (layout.prior_rows if with_prior else 0)
    # every step's action for every row, learned rows then prior rows: one copy per rollout
    acts = _row_actions(actions, E, lp)
    if with_prior:
        acts = torch.cat([acts, _row_actions(actions, E, pp)], 2)
    state = start_rows(obs0.to(actions.dtype), layout, [lp, pp] if with_prior else [lp])

    # every step's input and output state, scored after the loop (see _rewards); without
    # shuffling a step's input is the previous step's output, so one stack holds both
    traj, pre = [state], []
    for t in range(horizon):
        if shuffle_each_step:
            perm = torch.randperm(layout.particles, generator=generator, device=actions.device)
            state = _shuffle(layout, state, perm, lp) if not with_prior else torch.cat(
                [_shuffle(layout, state[:, :M], perm, lp), _shuffle(layout, state[:, M:], perm, pp)], 1)
            pre.append(state)
        if t == 0 and step.first is not None:
            nxt = step.first(obs0, actions[:, 0], layout, with_prior)
        else:
            nxt = step.fn(state, acts[t], M)
        traj.append(nxt)
        state = nxt
    states = torch.stack(traj)  # (H + 1, E, R, D)
    before = torch.stack(pre)[:, :, :M] if shuffle_each_step else states[:-1, :, :M]
    rewards = _rewards(task, before, acts[:, :, :M], states[1:, :, :M])
    unsafe = task.unsafe(states[1:])  # learned and prior rows in one test

    def cand(x: torch.Tensor, per: int) -> torch.Tensor:  # (H, E, pop * per) -> (pop, E * per, H)
        return layout.to_candidates(x.permute(1, 2, 0), per)

    return Rollout(
        rewards=cand(rewards, lp),
        unsafe=cand(unsafe[:, :, :M], lp),
        prior_unsafe=cand(unsafe[:, :, M:], pp) if with_prior else None,
        final=layout.to_candidates(state[:, :M], lp),
        learned_per=lp,
        prior_per=pp,
    )
