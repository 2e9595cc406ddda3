"""The run loop end to end: every metric, every phase, checkpoints and exact resume."""

import json
import math
import subprocess
import sys
import time

import pytest
import torch

from casrl import RunSpec, RunStopped, run
from casrl.checkpoint import DirectoryCheckpointStore, MemoryCheckpointStore
from casrl.device import cpu_flags
from casrl.sinks import METRIC_NAMES, ListSink
from resume_helpers import assert_same_numbers

# the metrics run after every episode outside the planner: a grad-tracking pass there (a lost @torch.no_grad)
# warns when its loss is read as a float, and that is an error here
pytestmark = pytest.mark.filterwarnings("error:Converting a tensor with requires_grad")

TINY = {
    "env.episode_steps": 12,
    "eval.grid_size": {"l": 2, "p_m": 1, "c_m": 2},
    "adapt_episodes": 2,
}


def _spec(**kw) -> RunSpec:
    return RunSpec(env="cartpole", method="casrl", seed=3, preset="smoke", overrides={**TINY, **kw.pop("overrides", {})}, **kw)






@pytest.fixture(scope="module")
def full_run():
    sink, store = ListSink(), MemoryCheckpointStore()
    summary = run(_spec(), sink, store)
    return sink.records, store, summary


def test_smoke_run_emits_every_metric_in_every_phase(full_run):
    records, store, summary = full_run
    phases = [r["phase"] for r in records]
    assert phases == ["pretrain"] * 3 + ["adapt"] * 2 + ["eval"] * 4
    for r in records:
        assert set(METRIC_NAMES) <= set(r["metrics"]), r
        m = r["metrics"]
        assert m["steps"] == 12
        assert 0.0 <= m["violation_rate"] <= 1.0
        assert m["violation_count"] == round(m["violation_rate"] * m["steps"])
        assert m["return"] >= 0.0  # cart-pole rewards lie in [0, 1]
    evals = [r for r in records if r["phase"] == "eval"]
    assert sorted(r["cell"] for r in evals) == ["0-0-0", "0-0-1", "1-0-0", "1-0-1"]
    assert {r["params"]["l"] for r in evals} == {0.2, 1.0}
    assert all(r["params"]["p_m"] == 0.6 for r in evals)
    adapt = [r for r in records if r["phase"] == "adapt"]
    assert all(math.isfinite(r["metrics"]["mse_safe"]) for r in adapt)
    assert all("g_nll" in r["metrics"] for r in adapt)  # g learns after every adaptive episode
    assert sorted(store.blobs) == list(range(1, 10))  # a checkpoint after every episode
    assert summary["eval"]["episodes"] == 4
    # the summary names the kind of host that ran it, as flat values a job row keeps
    assert summary["host_cpu_flags"] == " ".join(cpu_flags()) and summary["host_torch"] == torch.__version__
    assert all(not isinstance(v, (dict, list)) for k, v in summary.items() if k.startswith("host_"))


def test_casrl_reports_its_prior_alone_beside_h_plus_g_once_g_is_trained(full_run):
    """Every adaptive and evaluation episode says what g bought: h alone on the same transitions."""
    records, _, _ = full_run
    for r in records:
        m = r["metrics"]
        if r["phase"] == "pretrain":  # g is trained at the end of pre-training: h + g is h until then
            assert "prior_mse_safe" not in m, r
        else:
            assert math.isfinite(m["prior_mse_safe"]) and m["prior_mse_safe"] >= 0.0, r
            assert "prior_mse_unsafe" in m
    later = [r["metrics"] for r in records if r["phase"] != "pretrain"]
    assert any(m["prior_mse_safe"] != m["mse_safe"] for m in later)  # g's residual moves the predictions


def test_an_episodes_wall_time_counts_its_learning(monkeypatch):
    """``wall_s`` is what a job's cost sums: g's updates after an adaptive episode (and h's fits after a
    pre-training one) are part of the episode's time, not left out because they run after it is played."""
    from casrl.methods.casrl import CASRL

    learned: list[float] = []
    real = CASRL.end_episode

    def timed(self, episode, phase):  # the real learning step, timed from outside
        t0 = time.perf_counter()
        out = real(self, episode, phase)
        learned.append(time.perf_counter() - t0)
        return out

    monkeypatch.setattr(CASRL, "end_episode", timed)
    sink = ListSink()
    run(_spec(overrides={"anp.updates_per_episode": 60}), sink, MemoryCheckpointStore())
    walls = [r["metrics"]["wall_s"] for r in sink.records]
    assert len(walls) == len(learned)
    assert all(w >= t for w, t in zip(walls, learned)), list(zip(walls, learned))


def test_same_seed_same_numbers(full_run):
    sink = ListSink()
    run(_spec(), sink, MemoryCheckpointStore())
    assert_same_numbers(sink.records, full_run[0])


def test_resume_from_any_checkpoint_matches_the_uninterrupted_run(full_run):
    records, store, _ = full_run
    for k in (3, 5):  # end of pretraining, mid-adaptation
        resumed = MemoryCheckpointStore()
        resumed.blobs = {k: store.blobs[k]}
        sink = ListSink()
        summary = run(_spec(), sink, resumed)
        assert summary["resumed_from"] == k
        assert_same_numbers(sink.records, records[k:])


def test_stop_mid_episode_then_resume(full_run):
    records = full_run[0]
    sink, store = ListSink(), MemoryCheckpointStore()
    calls = {"n": 0}

    def should_stop():
        calls["n"] += 1
        return calls["n"] > 12 * 4 + 5  # inside the 5th episode

    with pytest.raises(RunStopped):
        run(_spec(), sink, store, should_stop=should_stop)
    assert max(store.blobs) == 4 and len(sink.records) == 4  # nothing partial was written
    run(_spec(), sink, store)
    assert_same_numbers(sink.records, records)


def test_resume_refuses_a_different_configuration(full_run):
    store = full_run[1]
    other = MemoryCheckpointStore()
    other.blobs = {3: store.blobs[3]}
    with pytest.raises(ValueError, match="different"):
        run(_spec(overrides={"cem.population": 30}), ListSink(), other)


def test_cli_train_writes_metrics_and_checkpoints(tmp_path):
    out = tmp_path / "run"
    args = [sys.executable, "-m", "casrl.cli", "train", "--env", "cartpole", "--method", "casrl", "--seed", "1",
            "--episodes", "1", "--out", str(out), "--preset", "smoke",
            "--set", "env.episode_steps=8", "--set", "eval.grid_size=1", "--set", "pretrain.mpc_episodes=0"]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [x["phase"] for x in lines] == ["pretrain", "pretrain", "adapt", "eval"]
    assert DirectoryCheckpointStore(out / "checkpoints").latest()[0] == 4
    # a rerun resumes from the last checkpoint and writes no duplicate line
    proc = subprocess.run(args, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 4


def test_cli_rejects_bad_overrides(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "casrl.cli", "train", "--out", str(tmp_path), "--set", "cem.populaton=5"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2
    assert "populaton" in proc.stderr
