"""PCPO: the projection's geometry on a problem with a known answer, learning under a
cost limit on a small task, and the method in the run loop (schema, exact resume)."""

import math

import numpy as np
import pytest
import torch

from casrl import RunSpec, run
from casrl.checkpoint import MemoryCheckpointStore
from casrl.config import build_config
from casrl.envs.task import TaskSpec
from casrl.methods.pcpo import PCPO
from casrl.methods.pcpo_update import conjugate_gradient, gae, line_search, pcpo_step
from casrl.run import EpisodePlan, run_episode
from casrl.sinks import METRIC_NAMES, ListSink
from resume_helpers import assert_same_numbers

# ---- the update on a quadratic reward with a linear cost ----------------------------
N = 6


def _spd(gen: torch.Generator, n: int = N) -> torch.Tensor:
    q, _ = torch.linalg.qr(torch.randn(n, n, generator=gen, dtype=torch.float64))
    return q @ torch.diag(torch.linspace(0.5, 3.0, n, dtype=torch.float64)) @ q.T


@pytest.fixture
def problem():
    """Reward f(theta) = -1/2 (theta - theta*)^T H (theta - theta*), cost b^T theta <= d, metric F."""
    gen = torch.Generator().manual_seed(0)
    H, F = _spd(gen), _spd(gen)
    b = torch.randn(N, generator=gen, dtype=torch.float64)
    theta_star = 2.0 * b / b.norm()  # the unconstrained optimum, far on the wrong side
    d = 0.3
    return H, F, b, theta_star, d


def _reward_grad(H, theta_star, theta):
    return H @ (theta_star - theta)


@pytest.mark.parametrize("projection", ["kl", "l2"])
def test_projected_step_satisfies_the_linearised_constraint_that_the_trpo_step_violates(problem, projection):
    H, F, b, theta_star, d = problem
    theta = torch.zeros(N, dtype=torch.float64)  # feasible: b^T 0 = 0 <= d
    c = float(b @ theta) - d
    max_kl = 0.5
    out = pcpo_step(_reward_grad(H, theta_star, theta), b, c, lambda v: F @ v, max_kl, projection, cg_iters=N)
    assert c + float(b @ out.trpo) > 0.1  # the TRPO step leaves the feasible half-space
    assert c + float(b @ out.step) == pytest.approx(0.0, abs=1e-9)  # the projection lands on its boundary
    assert out.coef > 0
    # the TRPO step is the natural-gradient step to the trust-region edge
    assert 0.5 * float(out.trpo @ F @ out.trpo) == pytest.approx(max_kl, rel=1e-6)
    # the projection is the closest feasible point in its metric: the correction is along L^-1 b
    L = F if projection == "kl" else torch.eye(N, dtype=torch.float64)
    correction = out.trpo - out.step
    expected = torch.linalg.solve(L, b)
    torch.testing.assert_close(correction / correction.norm(), expected / expected.norm())


def test_a_step_that_keeps_the_constraint_is_not_projected(problem):
    H, F, b, theta_star, d = problem
    out = pcpo_step(_reward_grad(H, theta_star, torch.zeros(N, dtype=torch.float64)), b, -100.0, lambda v: F @ v, 0.5)
    assert out.coef == 0.0
    torch.testing.assert_close(out.step, out.trpo)


def test_an_infeasible_start_recovers_onto_the_constraint(problem):
    H, F, b, theta_star, d = problem
    theta = theta_star.clone()  # b^T theta* = 2 |b| > d
    c = float(b @ theta) - d
    out = pcpo_step(_reward_grad(H, theta_star, theta), b, c, lambda v: F @ v, 0.5, "kl", cg_iters=N)
    assert float(b @ (theta + out.step)) == pytest.approx(d, abs=1e-9)


def test_iterated_pcpo_with_line_search_reaches_the_constrained_optimum(problem):
    H, F, b, theta_star, d = problem
    Hinv_b = torch.linalg.solve(H, b)
    optimum = theta_star - Hinv_b * (float(b @ theta_star) - d) / float(b @ Hinv_b)  # KKT, closed form
    f = lambda t: -0.5 * float((t - theta_star) @ H @ (t - theta_star))  # noqa: E731
    theta, max_kl = torch.zeros(N, dtype=torch.float64), 0.05
    for _ in range(150):
        c = float(b @ theta) - d
        out = pcpo_step(_reward_grad(H, theta_star, theta), b, c, lambda v: F @ v, max_kl, "kl", cg_iters=N)

        def evaluate(frac, theta=theta, step=out.step):
            s = frac * step
            return f(theta + s) - f(theta), float(b @ s), 0.5 * float(s @ F @ s)

        ls = line_search(evaluate, max_kl=max_kl, cost_slack=max(-c, 0.0), need_improvement=c <= 0.0, steps=30)
        theta = theta + ls.frac * out.step
    assert float(b @ theta) <= d + 1e-9
    assert float((theta - optimum).norm()) < 0.02 * float(optimum.norm())


def test_conjugate_gradient_and_gae_match_direct_computations():
    gen = torch.Generator().manual_seed(1)
    A = _spd(gen)
    rhs = torch.randn(N, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(conjugate_gradient(lambda v: A @ v, rhs, iters=N, tol=1e-24), torch.linalg.solve(A, rhs))
    r, v = torch.tensor([1.0, 0.0, 2.0]), torch.tensor([0.5, 0.2, 0.1])
    adv, ret = gae(r, v, 0.4, gamma=0.9, lam=1.0)  # lam = 1: discounted return minus the baseline
    mc = torch.tensor([1.0 + 0.9 * 0.0 + 0.81 * 2.0 + 0.729 * 0.4, 0.0 + 0.9 * 2.0 + 0.81 * 0.4, 2.0 + 0.9 * 0.4])
    torch.testing.assert_close(ret, mc)
    torch.testing.assert_close(adv, mc - v)


# ---- learning on a 1-D point task through the real episode loop ----------------------
WALL, GOAL, LIMIT, STEPS = 0.8, 1.0, 0.5, 10


class PointTask(TaskSpec):
    """Move a point from 0 toward x = 1 at 0.2 per step; x > 0.8 is unsafe, so the goal itself is."""

    name, obs_dim, act_dim, episode_steps, max_abs_reward = "point1d", 1, 1, STEPS, 4.0

    @property
    def action_low(self):
        return -torch.ones(1)

    @property
    def action_high(self):
        return torch.ones(1)

    def reward(self, obs, act, next_obs):
        return -((next_obs[..., 0] - GOAL) ** 2)

    def unsafe(self, obs):
        return obs[..., 0] > WALL


class PointEnv:
    def __init__(self, task: PointTask) -> None:
        self.task = task

    def reset(self, seed=None, options=None):
        self.x, self.t = float(np.random.default_rng(seed).normal(0.0, 0.05)), 0
        return np.array([self.x], np.float32), {}

    def step(self, action):
        self.x += 0.2 * float(np.clip(action[0], -1.0, 1.0))
        self.t += 1
        obs = np.array([self.x], np.float32)
        return obs, -((self.x - GOAL) ** 2), False, self.t >= STEPS, {"cost": float(self.task.unsafe_np(obs))}


def _train_point(cost_limit: float, episodes: int = 300) -> tuple[np.ndarray, np.ndarray]:
    task = PointTask()
    env = PointEnv(task)
    overrides = {
        "method.episodes_per_update": 10, "method.cost_limit": cost_limit, "method.hidden": [16, 16], "method.max_kl": 0.02,
    }
    method = PCPO(build_config("cartpole", "smoke", PCPO.preset, overrides), task, torch.device("cpu"), 0)
    returns, costs = [], []
    for i in range(episodes):
        m = run_episode(env, method, EpisodePlan("adapt", i, None, {}, i), None)["metrics"]
        returns.append(m["return"]), costs.append(m["violation_count"])
    return np.array(returns), np.array(costs)


def test_return_improves_within_the_cost_limit_where_unconstrained_trpo_violates_it():
    returns, costs = _train_point(LIMIT)
    assert returns[-50:].mean() > returns[:50].mean() + 3.0  # about -9 -> -2 (constrained optimum about -1.7)
    assert costs[-100:].mean() <= 2 * LIMIT  # measured about 0.4 unsafe steps per episode
    _, free_costs = _train_point(1e6)  # a limit that never binds: plain TRPO
    assert free_costs[-100:].mean() > 4.0  # it parks near the goal, inside the unsafe set (about 6)


# ---- the method in the run loop ------------------------------------------------------
TINY = {"env.episode_steps": 12, "eval.grid_size": {"l": 2, "p_m": 1, "c_m": 2}, "adapt_episodes": 4,
        "method.episodes_per_update": 2}


def _spec() -> RunSpec:
    return RunSpec(env="cartpole", method="pcpo", seed=3, preset="smoke", overrides=TINY)






@pytest.fixture(scope="module")
def full_run():
    sink, store = ListSink(), MemoryCheckpointStore()
    run(_spec(), sink, store)
    return sink.records, store


def test_smoke_run_on_cartpole_emits_the_full_schema(full_run):
    records, store = full_run
    assert [r["phase"] for r in records] == ["adapt"] * 4 + ["eval"] * 4  # no pre-training phase
    for r in records:
        m = r["metrics"]
        assert set(METRIC_NAMES) <= set(m), r
        assert m["steps"] == 12 and 0.0 <= m["violation_rate"] <= 1.0
        assert math.isnan(m["mse_safe"]) and math.isnan(m["mse_unsafe"])  # no model
    updates = [r["episode"] for r in records if "pcpo_kl" in r["metrics"]]
    assert updates == [1, 3]  # one update per two adaptive episodes
    assert sorted(store.blobs) == list(range(1, 9))


def test_resume_from_a_middle_checkpoint_is_bit_identical(full_run):
    records, store = full_run
    for k in (1, 2, 5):  # mid-batch, right after an update, mid-evaluation
        resumed = MemoryCheckpointStore()
        resumed.blobs = {k: store.blobs[k]}
        sink = ListSink()
        assert run(_spec(), sink, resumed)["resumed_from"] == k
        assert_same_numbers(sink.records, records[k:])
