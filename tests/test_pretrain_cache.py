"""Pre-training once per seed: a run that reuses another's gives the numbers it would have computed."""

from pathlib import Path

from casrl import RunSpec, run
from casrl.checkpoint import MemoryCheckpointStore
from casrl.pretrain_cache import DirectoryPretrainCache, MemoryPretrainCache
from casrl.sinks import TIMING_METRICS, ListSink
from resume_helpers import assert_same_numbers

TINY = {"env.episode_steps": 10, "eval.grid_size": {"l": 2, "p_m": 1, "c_m": 1}, "adapt_episodes": 3}
#: the study preset's propagation: deterministic rows, deduplicated for PETS but not for CASRL (its z)
MEMBER_MEAN = {"planner.learned_propagation": "member_mean", "planner.prior_propagation": "member_mean",
               "planner.common_random_numbers": True}


def _run(method: str, cache=None, store=None, **extra) -> tuple[list[dict], dict]:
    sink = ListSink()
    spec = RunSpec(env="cartpole", method=method, seed=1, preset="smoke", overrides={**TINY, **extra})
    out = run(spec, sink, store or MemoryCheckpointStore(), pretrain_cache=cache)
    return sink.records, out


def test_a_variant_started_from_another_variants_pretraining_computes_the_same_numbers() -> None:
    fresh, _ = _run("casrl-no-prior")
    cache = MemoryPretrainCache()
    _, first = _run("casrl", cache)
    assert first["pretrain_cache_hit"] is False and len(cache.blobs) == 1
    reused, second = _run("casrl-no-prior", cache)
    assert second["pretrain_cache_hit"] and second["pretrain_cache_key"] == first["pretrain_cache_key"]
    assert_same_numbers(reused, fresh)  # every metric of every phase, g_0's training after the cache included
    # a setting that acts only after pre-training (h refitted in the adaptive phase) shares the entry
    _, refit = _run("casrl", cache, **{"ensemble.refit_in_adapt": True})
    assert refit["pretrain_cache_hit"] and refit["pretrain_cache_key"] == first["pretrain_cache_key"]
    pre = [r for r in reused if r["phase"] == "pretrain"]
    assert pre and all(r["metrics"][m] == 0.0 for r in pre for m in TIMING_METRICS)  # no compute was spent on them
    # PETS pre-trains the same way where the planner's rows are the same (sampled propagation)
    pets_fresh, _ = _run("pets")
    pets, third = _run("pets", cache)
    assert third["pretrain_cache_hit"] and len(cache.blobs) == 1
    assert_same_numbers(pets, pets_fresh)


def test_pretraining_with_other_planner_rows_is_another_entry() -> None:
    """With deterministic rows PETS plans one row per member and CASRL one per particle: its T_pre
    MPC episodes then differ in float order, so the two never share an entry."""
    cache = MemoryPretrainCache()
    _, a = _run("casrl", cache, **MEMBER_MEAN)
    _, b = _run("pets", cache, **MEMBER_MEAN)
    assert not b["pretrain_cache_hit"] and a["pretrain_cache_key"] != b["pretrain_cache_key"]
    # and a change to pre-training itself is another entry
    _, c = _run("casrl", cache, **MEMBER_MEAN, **{"pretrain.random_episodes": 1})
    assert not c["pretrain_cache_hit"] and len(cache.blobs) == 3


def test_a_damaged_entry_is_ignored_and_a_cached_run_resumes_exactly(tmp_path: Path) -> None:
    cache = DirectoryPretrainCache(tmp_path / "pre")
    fresh, _ = _run("casrl", cache)
    (entry,) = (tmp_path / "pre").glob("*.pt")
    blob = bytearray(entry.read_bytes())
    blob[-100] ^= 0xFF
    entry.write_bytes(bytes(blob))
    again, out = _run("casrl", cache)
    assert out["pretrain_cache_hit"] is False  # the checksum fails: pre-trained afresh, same numbers
    assert_same_numbers(again, fresh)
    # a fresh cache entry, then a run that hits it, stops, and resumes from its checkpoint
    cache = MemoryPretrainCache()
    _run("casrl", cache)
    store = MemoryCheckpointStore()
    hit, _ = _run("casrl", cache, store=store)
    n_pre = sum(r["phase"] == "pretrain" for r in hit)
    resumed = MemoryCheckpointStore()
    resumed.blobs = {n_pre + 1: store.blobs[n_pre + 1]}
    rest, out = _run("casrl", cache, store=resumed)
    assert out["pretrain_cache_key"] is None and out["resumed_from"] == n_pre + 1  # a resumed run does not consult it
    assert_same_numbers(rest, hit[n_pre + 1:])


def test_refit_in_adapt_keeps_h_learning_and_g_on_the_current_residual() -> None:
    """``ensemble.refit_in_adapt``: h's holdout error is reported after every adaptive episode (it is
    fitted there), h's weights change between adaptive episodes, and the run stays exact on resume."""
    import pytest
    from casrl.run import resolve_config

    store = MemoryCheckpointStore()
    records, _ = _run("casrl", None, store=store, **{"ensemble.refit_in_adapt": True})
    adapt = [r for r in records if r["phase"] == "adapt"]
    assert adapt and all("h_holdout_mse" in r["metrics"] and "g_nll" in r["metrics"] for r in adapt)
    frozen, _ = _run("casrl")
    assert not any("h_holdout_mse" in r["metrics"] for r in frozen if r["phase"] == "adapt")
    # the refit changes the model the planner rolls out: the last adaptive episode's one-step error differs
    assert adapt[-1]["metrics"]["mse_safe"] != next(r for r in frozen if r["phase"] == "adapt" and r["episode"] == 2)["metrics"]["mse_safe"]
    # resumed after the first adaptive episode (h refitted, g's replay recomputed), the rest is exact
    k = records.index(adapt[0]) + 1
    resumed = MemoryCheckpointStore()
    resumed.blobs = {k: store.blobs[k]}
    rest, _ = _run("casrl", None, store=resumed, **{"ensemble.refit_in_adapt": True})
    assert_same_numbers(rest, records[k:])
    with pytest.raises(ValueError, match="refit_in_adapt"):
        resolve_config(RunSpec(method="casrl", overrides={"ensemble.refit_in_adapt": True, "anp.replay_pretrain": True}))
