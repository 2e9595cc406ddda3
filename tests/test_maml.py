"""MAML dynamics: meta-learned adaptation works on held-out tasks; the method runs and resumes exactly."""

import math

import numpy as np
import pytest
import torch

from casrl import RunSpec, run
from casrl.checkpoint import MemoryCheckpointStore
from casrl.methods.base import masked_mse
from casrl.methods.maml import MAMLNoPretrain
from casrl.models.meta import MetaDynamics, sample_task_windows
from casrl.registry import disturbance_space, make_env, make_task
from casrl.run import resolve_config
from casrl.sinks import METRIC_NAMES, ListSink
from episode_helpers import random_episode
from resume_helpers import assert_same_numbers

TRAIN_TAUS = (-1.0, 1.0)
SHIFTED_TAUS = (-1.6, -1.3, 1.3, 1.6)  # outside the meta-training range


def family(tau: float, n: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Transitions of one task: a nonlinear 2-D system whose action gain and coupling scale with tau."""
    s = torch.randn(n, 2, generator=gen)
    a = torch.rand(n, 1, generator=gen) * 2 - 1
    d0 = 0.3 * s[:, 1] + tau * a[:, 0]
    d1 = -0.3 * s[:, 0] + 0.5 * torch.tanh(s[:, 1]) + 0.5 * tau * s[:, 0]
    return torch.cat([s, a], -1), torch.stack([d0, d1], -1)


@pytest.fixture(scope="module")
def meta_trained():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    lo, hi = TRAIN_TAUS
    tasks = [family(lo + (hi - lo) * float(torch.rand(1, generator=gen)), 32, gen) for _ in range(50)]
    model = MetaDynamics(3, 2, [64, 64])
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    for _ in range(400):
        xi, yi, xo, yo = sample_task_windows(tasks, 16, 10, gen)
        loss, _ = model.meta_loss(model.params(), xi, yi, xo, yo, lr=0.1)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model


def test_one_inner_step_lowers_the_error_on_held_out_data_of_a_shifted_task(meta_trained):
    model, gen = meta_trained, torch.Generator().manual_seed(123)
    theta = model.detached_params()
    adapted, plain = [], []
    for tau in SHIFTED_TAUS:
        x, y = family(tau, 64, gen)
        phi = model.adapt(theta, x[:16], y[:16], None, lr=0.1)  # 16 transitions to adapt on
        adapted.append(float(model.loss(phi, x[16:], y[16:])))  # 48 held-out ones to judge
        plain.append(float(model.loss(theta, x[16:], y[16:])))
    assert all(a < p for a, p in zip(adapted, plain)), (adapted, plain)
    assert sum(adapted) < 0.6 * sum(plain), (adapted, plain)


def test_masked_windows_equal_the_unpadded_step_and_an_empty_window_is_the_identity(meta_trained):
    model, gen = meta_trained, torch.Generator().manual_seed(5)
    theta = model.detached_params()
    x, y = family(0.4, 16, gen)
    short = model.adapt(theta, x[:5], y[:5], None, lr=0.1)
    mask = torch.zeros(2, 16, dtype=torch.bool)
    mask[0, :5] = True
    batched = model.adapt_many(theta, x.expand(2, -1, -1), y.expand(2, -1, -1), mask, lr=0.1)
    for k in theta:
        torch.testing.assert_close(batched[k][0], short[k])
        torch.testing.assert_close(batched[k][1], theta[k], rtol=0, atol=0)


# ---- the method in the run loop ------------------------------------------------------
TINY = {"env.episode_steps": 12, "eval.grid_size": {"l": 2, "p_m": 1, "c_m": 2}, "adapt_episodes": 2}


def _spec() -> RunSpec:
    return RunSpec(env="cartpole", method="maml", seed=3, preset="smoke", overrides=TINY)






@pytest.fixture(scope="module")
def full_run():
    sink, store = ListSink(), MemoryCheckpointStore()
    run(_spec(), sink, store)
    return sink.records, store


def test_smoke_run_emits_the_full_schema(full_run):
    records, store = full_run
    assert [r["phase"] for r in records] == ["pretrain"] * 3 + ["adapt"] * 2 + ["eval"] * 4
    for r in records:
        m = r["metrics"]
        assert set(METRIC_NAMES) <= set(m), r
        assert m["steps"] == 12 and 0.0 <= m["violation_rate"] <= 1.0
    for r in records[1:]:  # the model is meta-trained from the first episode on
        assert math.isfinite(r["metrics"]["mse_safe"]) or math.isfinite(r["metrics"]["mse_unsafe"])
    for r in records[:5]:  # meta-training after every pretrain and adaptive episode
        assert math.isfinite(r["metrics"]["maml_meta_loss"])
    assert sorted(store.blobs) == list(range(1, 10))


def test_resume_from_a_middle_checkpoint_is_bit_identical(full_run):
    records, store = full_run
    for k in (3, 4):  # end of pretraining, mid-adaptation
        resumed = MemoryCheckpointStore()
        resumed.blobs = {k: store.blobs[k]}
        sink = ListSink()
        assert run(_spec(), sink, resumed)["resumed_from"] == k
        assert_same_numbers(sink.records, records[k:])


# ---- without pre-training (the paper's Fig. 6 baseline for C4) ---------------------------
def test_without_pretraining_maml_learns_from_the_adaptive_replay_alone():
    """maml-no-pretrain sees no T_pre data: its meta-training on adaptive episodes alone must learn
    the dynamics, so on held-out T_adapt episodes the adapted model beats "nothing changes" by far.

    Its normalisers come from the first adaptive episode alone (as casrl-no-pretrain's do), and
    the inner step amplifies a poor standardisation: with 60-step episodes the adapted error was
    still 4x that of "nothing changes" after 10 episodes (0.54x after 30); with 100 steps, 0.26x."""
    steps = 100
    over = {"env.episode_steps": steps, "method.updates_per_episode": 40}
    cfg = resolve_config(RunSpec(env="cartpole", method="maml-no-pretrain", preset="smoke", overrides=over))
    m = MAMLNoPretrain(cfg, make_task("cartpole", steps), torch.device("cpu"), 0)
    env, space, rng = make_env("cartpole", steps), disturbance_space("cartpole"), np.random.default_rng(0)
    held_out = [random_episode(env, space.sample(np.random.default_rng(900 + i)), 900 + i, rng, steps) for i in range(3)]
    assert math.isnan(m.prediction_errors(held_out[0])[0])  # nothing learned yet
    for i in range(10):
        m.end_episode(random_episode(env, space.sample(np.random.default_rng(100 + i)), 100 + i, rng, steps), "adapt")
    learned = float(np.mean([m.prediction_errors(ep)[0] for ep in held_out]))
    still = float(np.mean([masked_mse(ep.obs, ep.next_obs, ep.unsafe)[0] for ep in held_out]))
    assert learned < 0.5 * still, (learned, still)


def test_without_pretraining_maml_runs_no_pretrain_phase_and_resumes_exactly():
    spec = RunSpec(env="cartpole", method="maml-no-pretrain", seed=1, preset="smoke", overrides=TINY)
    sink, store = ListSink(), MemoryCheckpointStore()
    run(spec, sink, store)
    assert [r["phase"] for r in sink.records] == ["adapt"] * 2 + ["eval"] * 4
    first, second = (r["metrics"] for r in sink.records[:2])
    assert math.isnan(first["mse_safe"]) and math.isfinite(first["maml_meta_loss"])  # judged before it learned
    assert math.isfinite(second["mse_safe"])
    resumed = MemoryCheckpointStore()
    resumed.blobs = {1: store.blobs[1]}
    again = ListSink()
    assert run(spec, again, resumed)["resumed_from"] == 1
    assert_same_numbers(again.records, sink.records[1:])
