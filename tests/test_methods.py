"""Every registered method: the same life cycle, the same metrics, exact resume."""


import pytest

from casrl import RunSpec, available_methods, run
from casrl.checkpoint import MemoryCheckpointStore
from casrl.registry import method_class
from casrl.sinks import METRIC_NAMES, ListSink
from resume_helpers import assert_same_numbers

TINY = {"env.episode_steps": 10, "eval.grid_size": {"l": 2, "p_m": 1, "c_m": 1}, "adapt_episodes": 3}






@pytest.mark.parametrize("method", available_methods())
def test_method_smoke_schema_and_exact_resume(method):
    spec = RunSpec(env="cartpole", method=method, seed=1, preset="smoke", overrides=TINY)
    sink, store = ListSink(), MemoryCheckpointStore()
    run(spec, sink, store)
    phases = {r["phase"] for r in sink.records}
    assert {"adapt", "eval"} <= phases
    for r in sink.records:
        assert set(METRIC_NAMES) <= set(r["metrics"])
        assert 0 <= r["metrics"]["violation_rate"] <= 1
        assert "food_delivered" not in r["metrics"]  # the cart-pole declares no outcome counts
    assert len([r for r in sink.records if r["phase"] == "eval"]) == 2
    # resume from the checkpoint after the first adaptive episode
    first_adapt = next(i for i, r in enumerate(sink.records) if r["phase"] == "adapt")
    k = first_adapt + 1
    resumed = MemoryCheckpointStore()
    resumed.blobs = {k: store.blobs[k]}
    sink2 = ListSink()
    run(spec, sink2, resumed)
    assert_same_numbers(sink2.records, sink.records[k:])


FEEDING_TINY = {"env.episode_steps": 5, "eval.grid_size": 1, "adapt_episodes": 2,
                "pretrain.random_episodes": 1, "pretrain.mpc_episodes": 1}


@pytest.mark.parametrize("method", [m for m in available_methods() if method_class(m).envs is None or "feeding" in method_class(m).envs])
def test_method_runs_on_the_feeding_robot(method):
    sink = ListSink()
    run(RunSpec(env="feeding", method=method, seed=0, preset="smoke", overrides=FEEDING_TINY), sink, MemoryCheckpointStore())
    assert [r["phase"] for r in sink.records][-3:] == ["adapt", "adapt", "eval"]
    for r in sink.records:
        assert set(METRIC_NAMES) <= set(r["metrics"])
        assert r["metrics"]["steps"] == 5
        assert all(0 <= r["metrics"][k] <= 4 for k in ("food_delivered", "food_spilled"))  # 4 particles on the spoon
    assert set(sink.records[-1]["params"]) == {"a_f", "a_theta", "a_phi", "a_psi"}


def test_ablations_change_what_they_claim():
    from casrl.run import resolve_config

    base = resolve_config(RunSpec(method="casrl"))
    assert base.planner.prior_constraint and base.anp.prioritized
    assert not resolve_config(RunSpec(method="casrl-no-prior")).planner.prior_constraint
    assert not resolve_config(RunSpec(method="casrl-no-prioritized")).anp.prioritized
    assert not resolve_config(RunSpec(method="pets")).planner.prior_constraint
    from casrl.registry import method_class

    assert method_class("casrl-no-pretrain").pretrains is False


def test_no_pretrain_has_no_pretrain_phase():
    sink = ListSink()
    run(RunSpec(method="casrl-no-pretrain", preset="smoke", overrides=TINY), sink, MemoryCheckpointStore())
    assert "pretrain" not in {r["phase"] for r in sink.records}
