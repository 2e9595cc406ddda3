"""Lockstep evaluation (``eval.lockstep``): the evaluation episodes planned together, each on its own.

What must hold: a cell's numbers do not depend on which cells run beside it (alone or in
a batch, up to float order, which on these hosts leaves them equal), the same seed gives
the same numbers, a run stopped mid-evaluation resumes to the uninterrupted run's
numbers, the sequential mode is untouched, and configurations whose rollouts draw noise
per row are refused at configuration time.
"""

import math

import numpy as np
import pytest
import torch

from casrl import RunSpec, RunStopped, run
from casrl.checkpoint import MemoryCheckpointStore
from casrl.planning.cem import CEM, CEMConfig
from casrl.planning.mpc import MPCPlanner, PlannerConfig
from casrl.planning.rollout import JointStep
from casrl.registry import make_env
from casrl.run import _seed, resolve_config, run_lockstep
from casrl.sinks import ListSink
from resume_helpers import assert_same_numbers
from tiny_study import TINY_STUDY, trained

TINY = {**TINY_STUDY, "eval.grid_size": {"l": 2, "p_m": 1, "c_m": 2}}


def _spec(method: str = "casrl", **over) -> RunSpec:
    return RunSpec(env="cartpole", method=method, seed=3, preset="study", overrides={**TINY, **over}, threads=1)


@pytest.fixture(scope="module", params=["casrl", "pets", "casrl+evidence_gate", "casrl+validation_gate"])
def adapted(request):
    """A method after pre-training and adaptation, with its evaluation plans (a gate weighs each cell's own context)."""
    method_name, _, gate = request.param.partition("+")
    spec = _spec(method_name, **{"eval.lockstep": True}, **({f"anp.{gate}": True} if gate else {}))
    method, cfg, schedule, _ = trained(spec)
    return method, [p for p in schedule if p.phase == "eval"], cfg


def _envs(cfg, n):
    return [make_env("cartpole", cfg.env.episode_steps) for _ in range(n)]


def _first_actions(method, plans, cfg):
    """Each cell's first planned action, the cells planned together."""
    envs = _envs(cfg, len(plans))
    obs = np.stack([e.reset(seed=p.env_seed, options={"params": p.params})[0] for e, p in zip(envs, plans)])
    cells = method.lockstep_cells([_seed(3, 3, p.index) for p in plans])
    return method.act_many(cells, obs, "eval")


def test_a_cell_alone_gives_the_numbers_it_gives_in_the_batch(adapted):
    method, plans, cfg = adapted
    batched = _first_actions(method, plans, cfg)
    alone = np.concatenate([_first_actions(method, [p], cfg) for p in plans])
    # one control step: only float order can differ (the batched matmuls have more rows)
    np.testing.assert_allclose(alone, batched, rtol=1e-5, atol=1e-6)
    together = run_lockstep(_envs(cfg, len(plans)), method, plans, 3, None)
    assert len({round(r["metrics"]["return"], 9) for r in together}) == len(plans)  # the cells differ
    # whole episodes: a closed loop turns a last-bit difference into a different trajectory, so they are
    # compared where the kernels give bit-equal actions (every host tried so far; docs/lockstep.md)
    if np.array_equal(alone, batched):
        for j in (0, len(plans) - 1):
            one = run_lockstep(_envs(cfg, 1), method, [plans[j]], 3, None)[0]
            for key in ("return", "violation_rate", "mse_safe"):
                a, b = one["metrics"][key], together[j]["metrics"][key]
                assert (math.isnan(a) and math.isnan(b)) or a == b, (j, key, a, b)
    # and in another order: the cell's stream is its own, not a share of one stream
    reordered = run_lockstep(_envs(cfg, len(plans)), method, plans[::-1], 3, None)[::-1]
    for a, b in zip(reordered, together):
        assert math.isclose(a["metrics"]["return"], b["metrics"]["return"], rel_tol=1e-6, abs_tol=1e-9)


def test_cells_at_different_steps_of_their_episodes_are_refused(adapted):
    # one prior flag serves every cell's plan, read from the episodes' common step count
    method, plans, cfg = adapted
    envs = _envs(cfg, 2)
    obs = np.stack([e.reset(seed=p.env_seed, options={"params": p.params})[0] for e, p in zip(envs, plans[:2])])
    cells = method.lockstep_cells([_seed(3, 3, p.index) for p in plans[:2]])
    action = method.act_many(cells, obs, "eval")
    next_obs = envs[0].step(action[0])[0]
    method.observe_cell(cells[0], obs[0], action[0], next_obs, False)  # the second cell has not stepped
    with pytest.raises(AssertionError, match="different steps"):
        method.act_many(cells, np.stack([next_obs, obs[1]]), "eval")


def _score_both_ways(method, episode, k: int, with_prior: bool, seed: int = 7):
    """One cell's candidates scored as the sequential planner scores them (``Method.act``'s step, one start
    state) and as lockstep does (``lockstep_step`` of that cell alone, the start state per candidate), after
    the same ``k`` transitions of context and with the same latent draws."""
    method.reset_context()
    (cell,) = method.lockstep_cells([seed])
    for t in range(k):
        args = (episode.obs[t].numpy(), episode.act[t].numpy(), episode.next_obs[t].numpy(), bool(episode.unsafe[t]))
        method.observe(*args)
        method.observe_cell(cell, *args)
    obs = episode.obs[k]
    planner = method.planner
    gen = torch.Generator().manual_seed(0)
    pop = max(method.cfg.cem.populations())
    seqs = torch.rand(pop, method.cfg.planner.horizon, method.task.act_dim, generator=gen) * 2 - 1
    with torch.no_grad():
        method.dev_gen.manual_seed(seed)
        sequential = planner.score(obs, method.learned_step(method.context()) if hasattr(method, "learned_step")
                                   else method.h_step(), seqs, with_prior)
        cell.generator.manual_seed(seed)
        lockstep = planner.score(obs[None].repeat_interleave(pop, 0), method.lockstep_step([cell]), seqs, with_prior)
    method.reset_context()
    return sequential, lockstep


@pytest.mark.parametrize("with_prior", [True, False], ids=["prior rows", "learned rows only"])
def test_lockstep_scores_a_cell_as_the_sequential_planner_does(adapted, with_prior):
    # the lockstep path's own rollout (per-cell context and latents, batched attention, start rows per
    # candidate) against the sequential one on the same candidates: with and without the prior block,
    # the two layouts a run with planner.prior_constraint_until plans with before and after its switch
    method, _, _ = adapted
    episode = method.pretrain_data.episodes[-1]  # every model-based method keeps T_pre
    for k in (1, len(episode) - 1):
        sequential, lockstep = _score_both_ways(method, episode, k, with_prior)
        torch.testing.assert_close(lockstep, sequential, rtol=1e-4, atol=1e-3)
        assert sequential.std() > 0  # the candidates are told apart


@pytest.fixture(scope="module")
def lockstep_run():
    sink, store = ListSink(), MemoryCheckpointStore()
    run(_spec(**{"eval.lockstep": True}), sink, store)
    return sink.records, store


def test_same_seed_same_numbers_and_every_cell_is_recorded(lockstep_run):
    records, _ = lockstep_run
    evals = [r for r in records if r["phase"] == "eval"]
    assert [r["episode"] for r in evals] == [0, 1, 2, 3]
    assert all(r["metrics"]["steps"] == 12 and r["metrics"]["planning_ms"] > 0 for r in evals)
    sink = ListSink()
    run(_spec(**{"eval.lockstep": True}), sink, MemoryCheckpointStore())
    assert_same_numbers(sink.records, records)


def test_stop_mid_evaluation_then_resume(lockstep_run):
    records, _ = lockstep_run
    n_before_eval = sum(r["phase"] != "eval" for r in records)
    sink, store = ListSink(), MemoryCheckpointStore()
    seen = {"eval_steps": 0}

    def should_stop() -> bool:
        if len(sink.records) < n_before_eval:
            return False
        seen["eval_steps"] += 1
        return seen["eval_steps"] > 5  # inside the lockstep group

    with pytest.raises(RunStopped):
        run(_spec(**{"eval.lockstep": True}), sink, store, should_stop=should_stop)
    assert len(sink.records) == n_before_eval and max(store.blobs) == n_before_eval  # no partial group written
    summary = run(_spec(**{"eval.lockstep": True}), sink, store)
    assert summary["resumed_from"] == n_before_eval
    assert_same_numbers(sink.records, records)


def test_lockstep_differs_from_sequential_only_in_the_evaluation(lockstep_run):
    records, _ = lockstep_run
    sink = ListSink()
    run(_spec(), sink, MemoryCheckpointStore())
    before = [r for r in sink.records if r["phase"] != "eval"]
    assert_same_numbers([r for r in records if r["phase"] != "eval"], before)
    # the option at its default leaves the configuration's dump (so run keys and fingerprints) as it was
    assert "lockstep" not in resolve_config(_spec()).model_dump()["eval"]


def test_rollouts_that_draw_noise_per_row_are_refused():
    with pytest.raises(ValueError, match="eval.lockstep"):
        resolve_config(_spec(**{"eval.lockstep": True, "planner.learned_propagation": "sampled"}))
    with pytest.raises(ValueError, match="eval.lockstep"):
        resolve_config(_spec("pets", **{"eval.lockstep": True, "planner.propagation": "ts_1",
                                         "planner.learned_propagation": "member_mean"}))


def test_plan_many_finds_each_problems_own_optimum():
    """Two problems with different optima in one batched plan: each gets its own, as alone."""

    class Task:
        obs_dim, act_dim, max_abs_reward = 1, 1, 1.0
        action_low, action_high = torch.tensor([-1.0]), torch.tensor([1.0])

        @staticmethod
        def reward(pre, act, post):  # the best action drives the state to 0 in one step
            return -(post[..., 0] ** 2)

        @staticmethod
        def unsafe(states):
            return torch.zeros(states.shape[:-1], dtype=torch.bool)

    step = JointStep(lambda both, act, m: both + 0.5 * act)
    cem_cfg = CEMConfig(kind="cem", population=200, elites=20, iterations=4)
    pc = PlannerConfig(horizon=1, particles=1, learned_constraint=False, prior_constraint=False,
                       learned_propagation="member_mean", prior_propagation="member_mean", cvar_alpha=1.0)
    planner = MPCPlanner(Task, cem_cfg, pc, torch.Generator().manual_seed(0), 1, torch.device("cpu"))
    cems = [CEM(cem_cfg, planner.low, planner.high, 1, torch.Generator().manual_seed(s)) for s in (1, 2)]
    actions = planner.plan_many(torch.tensor([[0.4], [-0.3]]), step, False, cems)
    assert actions.shape == (2, 1)
    assert abs(float(actions[0, 0]) + 0.8) < 0.05 and abs(float(actions[1, 0]) - 0.6) < 0.05
    alone = CEM(cem_cfg, planner.low, planner.high, 1, torch.Generator().manual_seed(2))
    single = planner.plan_many(torch.tensor([[-0.3]]), step, False, [alone])
    assert torch.equal(single[0], actions[1])
