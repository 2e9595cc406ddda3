"""MAML dynamics: meta-learned adaptation works on held-out tasks; the method runs and resumes exactly."""

import math

import pytest
import torch

from casrl import RunSpec, run
from casrl.checkpoint import MemoryCheckpointStore
from casrl.models.meta import MetaDynamics, sample_task_windows
from casrl.sinks import METRIC_NAMES, ListSink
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
