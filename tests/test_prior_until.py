"""``planner.prior_constraint_until``: h's prior constraint guards an episode's first N control steps only."""

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from casrl import RunSpec
from casrl.planning.mpc import PlannerConfig
from casrl.pretrain_cache import pretrain_key
from casrl.registry import make_env, make_task, method_class
from casrl.run import resolve_config, run_lockstep
from tiny_study import TINY_STUDY, trained

STEPS = 12  # TINY_STUDY's episode length


def _adaptive_episodes(**extra: object) -> tuple[list[bool], np.ndarray, list[bool]]:
    """The prior flag and the action of every control step of two adaptive episodes, then the prior
    flags of a lockstep evaluation's steps."""
    overrides = {**TINY_STUDY, "adapt_episodes": 2, "eval.lockstep": True, "eval.grid_size": 2, **extra}
    spec = RunSpec(env="cartpole", method="casrl", seed=5, preset="study", overrides=overrides, threads=1)
    flags: list[bool] = []
    actions: list[np.ndarray] = []
    lock_flags: list[bool] = []
    phase: list[str] = []

    def record(method, plan):  # noqa: ANN001, ANN202
        """Before the first episode, wrap the planner so each call's prior flag is recorded."""
        if not phase:
            def recording_plan(obs, step, with_prior, constraints=None, should_stop=None):  # noqa: ANN001, ANN202
                a = plan_one(obs, step, with_prior, constraints, should_stop)
                if phase[-1] == "adapt":
                    flags.append(with_prior)
                    actions.append(a.numpy().copy())
                return a

            def recording_plan_many(obs, step, with_prior, *rest, **kw):  # noqa: ANN001, ANN202
                lock_flags.append(with_prior)
                return plan_many(obs, step, with_prior, *rest, **kw)

            plan_one, plan_many = method.planner.plan, method.planner.plan_many
            method.planner.plan, method.planner.plan_many = recording_plan, recording_plan_many
        phase.append(plan.phase)

    method, cfg, schedule, _ = trained(spec, before=record)
    phase.append("eval")
    evals = [p for p in schedule if p.phase == "eval"][:2]
    run_lockstep([make_env("cartpole", cfg.env.episode_steps) for _ in evals], method, evals, spec.seed, None)
    return flags, np.stack(actions), lock_flags


def test_the_prior_constraint_stops_after_n_transitions_in_adaptation_and_in_lockstep() -> None:
    flags, _, lock = _adaptive_episodes(**{"planner.prior_constraint_until": 5})
    assert flags == ([True] * 5 + [False] * (STEPS - 5)) * 2  # the count starts again with each episode
    assert lock == [True] * 5 + [False] * (STEPS - 5)


def test_its_ends_are_the_paper_and_the_no_prior_ablation_bit_for_bit() -> None:
    flags, default, _ = _adaptive_episodes()
    assert flags == [True] * 2 * STEPS
    _, never_off, _ = _adaptive_episodes(**{"planner.prior_constraint_until": 10_000})
    assert np.array_equal(default, never_off)
    flags, off_at_once, _ = _adaptive_episodes(**{"planner.prior_constraint_until": 0})
    _, no_prior, _ = _adaptive_episodes(**{"planner.prior_constraint": False})
    assert flags == [False] * 2 * STEPS and np.array_equal(off_at_once, no_prior)
    # here the prior constraint never binds (h after two tiny T_pre episodes), so these equalities say only
    # that the setting reaches nothing but the flag; that the flag changes plans where the prior constraint
    # binds is test_planner's test_the_prior_flag_is_what_keeps_it_out


def test_it_is_refused_where_there_is_no_prior_constraint_to_limit() -> None:
    with pytest.raises((ValidationError, ValueError), match="prior_constraint_until"):
        resolve_config(RunSpec(env="cartpole", method="pets", seed=0, preset="smoke",
                               overrides={"planner.prior_constraint_until": 20}))


def test_it_leaves_pretraining_and_recorded_keys_alone() -> None:
    def key(**extra: object) -> str:
        spec = RunSpec(env="cartpole", method="casrl", seed=5, preset="study", overrides={**TINY_STUDY, **extra})
        cfg = resolve_config(spec)
        method = method_class("casrl")(cfg, make_task("cartpole", cfg.env.episode_steps), torch.device("cpu"), spec.seed)
        return pretrain_key("cartpole", spec.seed, method.pretrain_signature())

    assert key() == key(**{"planner.prior_constraint_until": 20})
    assert key() != key(**{"planner.delta": 0.2})  # the key does see planner settings that pre-training uses
    assert "prior_constraint_until" not in PlannerConfig().model_dump()
