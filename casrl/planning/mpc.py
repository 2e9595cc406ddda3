"""Constrained, risk-averse CEM model-predictive control (paper Sec. V).

Every model-based method plans through this one class; what differs between them is
the :class:`~casrl.planning.rollout.StepFn` they hand it (h + g for CASRL, the ensemble
alone for PETS, the adapted network for MAML) and which constraint terms are on.

A plan can be stopped part-way: ``should_stop`` (passed to :meth:`MPCPlanner.plan`, or
set for every planner call inside a block by :func:`stop_check`, as the run loop does) is
polled before each CEM iteration and before each horizon step of a rollout, and
:class:`~casrl.planning.cem.PlanningStopped` is raised when it fires.  At a large
population one iteration takes seconds and one horizon step a fraction of that, so a
cancelled job stops within about a horizon step instead of after the whole plan.
"""

from __future__ import annotations

import contextlib
import ctypes
import sys
import time
from collections.abc import Callable, Iterator
from contextvars import ContextVar
from dataclasses import dataclass
from typing import Literal

import torch
from pydantic import Field, model_validator

from casrl.config_section import Section
from casrl.envs.task import TaskSpec
from casrl.planning.cem import CEM, CEMConfig, StopCheck, check_stop, drive
from casrl.planning.objective import augmented_return, cvar, default_lambda
from casrl.planning.rollout import JointStep, ParticleLayout, StepFn, TrajectoryStep, sample_trajectories

#: the stop check of the block running now (:func:`stop_check`); a plan without its own uses it
_STOP_CHECK: ContextVar[StopCheck | None] = ContextVar("casrl_planner_stop_check", default=None)


@contextlib.contextmanager
def stop_check(should_stop: StopCheck | None) -> Iterator[None]:
    """Every :meth:`MPCPlanner.plan` inside the block polls ``should_stop`` (None: none does).

    Why ambient rather than an argument of ``Method.act``: methods call their planner
    themselves (model-based ones through ``ModelBasedMethod.plan``, MAML and the oracle
    directly), and the run loop, which owns the stop check, should not depend on each of
    them forwarding it.  The run loop sets it around an episode (``casrl.run.run_episode``).
    """
    token = _STOP_CHECK.set(should_stop)
    try:
        yield
    finally:
        _STOP_CHECK.reset(token)


def throttled(should_stop: StopCheck | None, interval_s: float) -> StopCheck | None:
    """``should_stop``, asked at most once per ``interval_s`` (counted from now); False in between.

    Why: a plan polls before every CEM iteration and horizon step, thousands of times a
    second on a small population.  The caller's check may cost a lock or a read, and a
    caller may count its calls as control steps; throttled, a plan that finishes within
    ``interval_s`` never calls it, and a long one calls it a few times a second, which
    delays a stop by at most ``interval_s``.
    """
    if should_stop is None:
        return None
    last = time.monotonic()

    def check() -> bool:
        nonlocal last
        now = time.monotonic()
        if now - last < interval_s:
            return False
        last = now
        return should_stop()

    return check


def _checked_step(step: StepFn, should_stop: StopCheck) -> StepFn:
    """``step`` with ``should_stop`` polled before every call, i.e. before every horizon step.

    The wrapped step computes exactly what ``step`` computes; a :class:`JointStep` stays a
    ``JointStep`` (its first step too), so the rollout takes the same path.
    """

    def guard(fn: Callable) -> Callable:  # type: ignore[type-arg]
        def checked(*args: object) -> object:
            check_stop(should_stop)
            return fn(*args)

        return checked

    if isinstance(step, JointStep):
        return JointStep(guard(step.fn), guard(step.first) if step.first is not None else None)
    if isinstance(step, TrajectoryStep):  # one call per rollout: polled once per CEM iteration
        return TrajectoryStep(guard(step.trajectory))
    return guard(step)  # type: ignore[return-value]


@dataclass(frozen=True)
class Constraints:
    """Which state constraints one planning call applies (each also needs its config switch on)."""

    learned: bool = True
    prior: bool = True


NO_STATE_CONSTRAINTS = Constraints(False, False)
LEARNED_ONLY = Constraints(True, False)

Propagation = Literal["sampled", "member_mean", "ensemble_mean"]


class PlannerConfig(Section):
    added_later = frozenset({"constraint_horizon", "prior_constraint_until"})

    horizon: int = Field(20, ge=1, le=1000)
    particles: int = Field(20, ge=1, le=10_000)
    propagation: Literal["ts_inf", "ts_1"] = Field(
        "ts_inf", description="particle-to-member assignment: fixed over the horizon (ts_inf) or redrawn each step (ts_1)"
    )
    learned_propagation: Propagation = Field(
        "sampled",
        description="learned rollout: sampled = mean + sigma * eps per particle (PETS, the paper); "
        "member_mean = each member's mean, no aleatoric noise; ensemble_mean = the members' average",
    )
    prior_propagation: Propagation = Field("sampled", description="prior (h-only) rollout, same choices")
    first_step_once: bool = Field(
        True, description="run the first horizon step's networks once per candidate (all its rows share state and action)"
    )
    common_random_numbers: bool = Field(
        False, description="every candidate sees the same noise and latent draws per particle (fair comparisons)"
    )
    cvar_alpha: float = Field(0.2, gt=0.0, le=1.0, description="1.0 = risk-neutral mean over particles")
    lam: float | None = Field(None, ge=0.0, description="penalty weight; None = 2 * max|r| * horizon")
    delta: float = Field(0.0, ge=0.0, lt=1.0, description="allowed Pr(unsafe) per step")
    constraint_horizon: int | None = Field(
        None, ge=1, description="the state constraints judge only the first k steps of the horizon (None = all); "
        "a deviation from the paper, whose constraints span the reward's horizon (docs/probes.md)"
    )
    action_cost: float = Field(0.01, ge=0.0, description="planning reward -= action_cost * ||a||^2")
    learned_constraint: bool = True
    prior_constraint: bool = True
    prior_constraint_until: int | None = Field(
        None, ge=0, description="CASRL: the prior constraint judges plans only while the episode has seen "
        "fewer than this many transitions, and h's prior rollout is skipped after that (None = the whole episode, "
        "the paper); g has seen the episode by then, and h alone, blind to the episode's parameters, is what refuses "
        "good plans (a deviation; docs/probes.md, batch 14)"
    )
    action_constraint: bool = True
    dtype: Literal["auto", "float32", "bfloat16"] = Field(
        "auto",
        description="network passes' precision; auto = bfloat16 for large batches on CPUs with AMX or on CUDA, else float32",
    )
    context_size: int = Field(200, ge=0, le=100_000, description="most recent transitions of the episode used as context")

    @model_validator(mode="after")
    def _consistent(self) -> PlannerConfig:
        if self.propagation == "ts_1" and "ensemble_mean" in (self.learned_propagation, self.prior_propagation):
            raise ValueError("planner.propagation=ts_1 reassigns members per step; ensemble_mean has none to reassign")
        return self

    @model_validator(mode="after")
    def _until_needs_the_prior(self) -> PlannerConfig:
        if self.prior_constraint_until is not None and not self.prior_constraint:
            raise ValueError("planner.prior_constraint_until limits the prior constraint, which planner.prior_constraint: "
                             "false (or this method) switches off; leave it unset")
        return self

    def distinct_per(self, mode: str, particles_per_member: int, latent: bool = False) -> int:
        """Distinct rows per member and candidate for a rollout propagated by ``mode``.

        Rows are duplicates when nothing random separates particles of one member: no
        aleatoric noise (not ``sampled``), a fixed member (TS-inf), and no per-particle
        latent (CASRL's z makes every learned particle its own trajectory).
        """
        if mode == "sampled" or self.propagation == "ts_1" or latent:
            return particles_per_member
        return 1


def _cpu_has_amx() -> bool:
    try:
        with open("/proc/cpuinfo") as fh:
            return "amx_bf16" in fh.read(200_000)
    except OSError:
        return False


#: below this many rows per network pass, bf16's cast overhead outweighs its faster matmuls
BF16_MIN_ROWS = 4096


def resolve_dtype(choice: str, device: torch.device, rows: int = BF16_MIN_ROWS) -> torch.dtype:
    if choice == "float32":
        return torch.float32
    if choice == "bfloat16":
        return torch.bfloat16
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float32
    return torch.bfloat16 if (_cpu_has_amx() and rows >= BF16_MIN_ROWS) else torch.float32


_MALLOC_TUNED = False


def keep_freed_memory_in_heap() -> bool:
    """Stop glibc from handing freed MB-sized blocks back to the OS (once per process).

    A control step allocates and frees a few thousand 0.1-3 MB activation tensors.  By
    default glibc serves blocks above a moving threshold with fresh ``mmap``s and trims
    the heap top back to the OS, so those tensors page-fault in again at every step
    (measured: ~250,000 minor faults per control step, 20-40 % of its time, more in VMs).
    Raising the mmap (32 MB) and trim (1 GB) thresholds keeps that memory in the heap
    for reuse; the price is a resident heap at its high-water mark.  The setting is
    process-wide, made only by planners with batches large enough to matter; no effect
    off glibc.
    """
    global _MALLOC_TUNED
    if _MALLOC_TUNED or not sys.platform.startswith("linux"):
        return _MALLOC_TUNED
    try:
        libc = ctypes.CDLL(None)
        m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
        ok = libc.mallopt(m_mmap_threshold, 32 << 20) == 1 and libc.mallopt(m_trim_threshold, 1 << 30) == 1
    except (OSError, AttributeError):
        ok = False
    _MALLOC_TUNED = ok
    return ok


class MPCPlanner:
    def __init__(
        self,
        task: TaskSpec,
        cem_cfg: CEMConfig,
        cfg: PlannerConfig,
        generator: torch.Generator,
        members: int,
        device: torch.device,
        learned_per: int | None = None,
        prior_per: int | None = None,
    ) -> None:
        """``learned_per``/``prior_per``: distinct rows per member and candidate (None = every particle)."""
        self.task, self.cfg, self.generator, self.device = task, cfg, generator, device
        self.low = task.action_low.to(device)
        self.high = task.action_high.to(device)
        self.cem = CEM(cem_cfg, self.low, self.high, cfg.horizon, generator)
        self.layout = ParticleLayout(cem_cfg.population, cfg.particles, members, learned_per, prior_per)
        self.lam = cfg.lam if cfg.lam is not None else default_lambda(
            task.max_abs_reward + cfg.action_cost * float(((self.high - self.low) ** 2).sum()), cfg.horizon
        )
        self.compute_dtype = resolve_dtype(cfg.dtype, device, cem_cfg.population * cfg.particles)
        if device.type == "cpu" and cem_cfg.population * cfg.particles >= BF16_MIN_ROWS:
            keep_freed_memory_in_heap()

    def autocast(self) -> contextlib.AbstractContextManager:
        """Network passes run in ``compute_dtype``; states and returns stay float32."""
        if self.compute_dtype == torch.float32:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=self.compute_dtype)

    def reset(self) -> None:
        self.cem.reset()

    def score(
        self,
        obs: torch.Tensor,
        step: StepFn,
        samples: torch.Tensor,
        with_prior: bool,
        constraints: Constraints | None = None,
    ) -> torch.Tensor:
        """CVaR_alpha of the augmented return for each candidate ``(pop, H, A)``.

        ``constraints`` switches state constraints off for this call only (e.g. the
        unconstrained MPC of T_pre); None = the configuration's.  The configuration
        itself is never mutated.
        """
        cfg = self.cfg
        learned_on, prior_on = cfg.learned_constraint, cfg.prior_constraint
        if constraints is not None:
            learned_on, prior_on = learned_on and constraints.learned, prior_on and constraints.prior
        inside = (samples >= self.low) & (samples <= self.high)
        actions = torch.maximum(torch.minimum(samples, self.high), self.low)
        layout = self.layout.with_pop(samples.shape[0])
        roll = sample_trajectories(
            obs, actions, self.task, step, layout, with_prior,
            shuffle_each_step=cfg.propagation == "ts_1", generator=self.generator,
        )
        # distinct rows stand for every particle they duplicate: fractions and CVaR are over P
        rewards = layout.expand_particles(roll.rewards, roll.learned_per)
        rewards = rewards - cfg.action_cost * (actions**2).sum(-1).unsqueeze(1)
        unsafe = layout.expand_particles(roll.unsafe, roll.learned_per) if learned_on else None
        prior_unsafe = None
        if with_prior and prior_on and roll.prior_unsafe is not None:
            prior_unsafe = layout.expand_particles(roll.prior_unsafe, roll.prior_per)
        values = augmented_return(
            rewards,
            self.lam,
            cfg.delta,
            unsafe_learned=self._within_constraint_horizon(unsafe),
            unsafe_prior=self._within_constraint_horizon(prior_unsafe),
            action_oob=~inside.all(-1) if cfg.action_constraint else None,
        )
        return cvar(values, cfg.cvar_alpha)

    def _within_constraint_horizon(self, unsafe: torch.Tensor | None) -> torch.Tensor | None:
        """``(pop, particles, H)`` unsafe flags with the steps past ``constraint_horizon`` cleared."""
        k = self.cfg.constraint_horizon
        if unsafe is None or k is None or k >= unsafe.shape[-1]:
            return unsafe
        return torch.cat([unsafe[..., :k], torch.zeros_like(unsafe[..., k:])], -1)

    @torch.no_grad()
    def plan(
        self,
        obs: torch.Tensor,
        step: StepFn,
        with_prior: bool,
        constraints: Constraints | None = None,
        should_stop: StopCheck | None = None,
    ) -> torch.Tensor:
        """First action of the chosen sequence for the current state.

        ``should_stop`` (default: the enclosing :func:`stop_check`'s) is polled before each
        CEM iteration and each horizon step; :class:`~casrl.planning.cem.PlanningStopped`
        is raised when it fires.
        """
        obs = obs.to(self.device, torch.float32)
        step, should_stop, precision = self._prepare(step, should_stop)
        with precision:
            seq = self.cem.optimize(lambda s: self.score(obs, step, s, with_prior, constraints), should_stop)
        return seq[0].clamp(self.low, self.high)

    def _prepare(
        self, step: StepFn, should_stop: StopCheck | None
    ) -> tuple[StepFn, StopCheck | None, contextlib.AbstractContextManager]:
        """What every plan does first: the stop check (the call's, else the enclosing block's), the step
        polling it before each horizon step, and the precision the networks run in."""
        # steps that cast their weights once themselves skip autocast (a cast per op per call)
        own = getattr(step, "handles_dtype", False)
        if should_stop is None:
            should_stop = _STOP_CHECK.get()
        if should_stop is not None:
            step = _checked_step(step, should_stop)
        return step, should_stop, contextlib.nullcontext() if own else self.autocast()

    @torch.no_grad()
    def plan_many(
        self,
        obs: torch.Tensor,
        step: StepFn,
        with_prior: bool,
        cems: list[CEM],
        constraints: Constraints | None = None,
        should_stop: StopCheck | None = None,
    ) -> torch.Tensor:
        """First actions ``(B, A)`` for ``B`` independent problems (lockstep evaluation), planned together.

        Each problem has its own state ``obs[b]`` and its own search ``cems[b]`` (warm start and
        random stream); every CEM iteration scores all problems' candidates in one rollout,
        cell-major along the population axis, so ``step`` sees ``B`` equal blocks of rows and
        each problem's candidates start from its own state.  A problem's numbers depend on the
        others only through float reduction order (the batched matmuls' shapes).
        """
        obs = obs.to(self.device, torch.float32)
        step, should_stop, precision = self._prepare(step, should_stop)

        def score(samples: list[torch.Tensor]) -> list[torch.Tensor]:
            sizes = [x.shape[0] for x in samples]
            if len(set(sizes)) != 1:
                raise AssertionError(f"lockstep searches drew different populations: {sizes}")
            starts = obs.repeat_interleave(sizes[0], 0)
            return list(self.score(starts, step, torch.cat(samples), with_prior, constraints).split(sizes))

        with precision:
            chosen = drive([c.search() for c in cems], score, cems[0].cfg.iterations, should_stop)
        return torch.stack([seq[0] for seq in chosen]).clamp(self.low, self.high)

    def state_dict(self) -> dict:
        return {"cem": self.cem.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.cem.load_state_dict(state["cem"])
