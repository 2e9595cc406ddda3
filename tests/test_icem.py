"""iCEM (cem.kind=icem) and the executed-action choice, on problems with known answers."""

import pytest
import torch
from pydantic import ValidationError

from casrl.planning.cem import CEM, CEMConfig, colored_noise
from casrl.planning.mpc import MPCPlanner, PlannerConfig

from test_planner import PointTask, exact_step


def _lag1_autocorr(x: torch.Tensor) -> float:
    a, b = x[:, :-1].flatten(), x[:, 1:].flatten()
    return float(torch.corrcoef(torch.stack([a, b]))[0, 1])


def test_colored_noise_has_unit_variance_and_more_correlation_with_beta():
    gen = torch.Generator().manual_seed(0)
    corr = {}
    for beta in (0.0, 1.0, 2.0):
        x = colored_noise(4000, 20, 1, beta, gen)
        assert x.shape == (4000, 20, 1)
        assert abs(float(x.std()) - 1.0) < 0.25  # the construction normalises by the theoretical std
        corr[beta] = _lag1_autocorr(x[..., 0])
    assert abs(corr[0.0]) < 0.05
    assert corr[0.0] + 0.2 < corr[1.0] < corr[2.0]
    assert corr[2.0] > 0.6


def test_icem_finds_the_quadratic_optimum_with_a_third_of_the_samples():
    target = torch.tensor([[0.3, -0.5], [0.7, 0.1], [-0.2, 0.9]])
    cfg = CEMConfig(kind="icem", population=100, elites=10, iterations=8, noise_beta=0.0)
    seen = []

    def score(s):
        seen.append(s.shape[0])
        return -((s - target) ** 2).sum((-1, -2))

    best = CEM(cfg, -torch.ones(2), torch.ones(2), 3, torch.Generator().manual_seed(0)).optimize(score)
    assert torch.allclose(best, target, atol=0.08)
    assert sum(seen) < 200 * 8 / 3  # the CEM test uses 200 x 8


def test_icem_population_decays_and_keeps_the_best_and_the_mean():
    cfg = CEMConfig(kind="icem", population=100, elites=10, iterations=4, population_decay=1.25, execute="best")
    assert cfg.populations() == [100, 80, 64, 51]
    batches = []

    def score(s):
        batches.append(s.clone())
        return -(s**2).sum((-1, -2))

    cem = CEM(cfg, -torch.ones(1), torch.ones(1), 5, torch.Generator().manual_seed(1))
    best = cem.optimize(score)
    assert [b.shape[0] for b in batches] == cfg.populations()
    for prev, cur in zip(batches[:-1], batches[1:]):
        prev_best = prev[torch.argmax(-(prev**2).sum((-1, -2)))]
        assert (cur == prev_best).all(-1).all(-1).any()  # the best so far is always a candidate
    assert torch.equal(best, min(torch.cat(batches), key=lambda s: float((s**2).sum())))
    # the elites shifted to the next control step are candidates of its first iteration
    shifted = cem.state_dict()["shifted"]
    assert shifted.shape == (2, 5, 1)
    batches.clear()
    cem.optimize(score)
    assert torch.equal(batches[0][-shifted.shape[0]:], shifted)
    cem.reset()
    assert cem.state_dict()["shifted"] is None


def test_elite_mean_is_executed_when_asked():
    cfg = CEMConfig(population=50, elites=5, iterations=1, execute="elite_mean")
    got = {}

    def score(s):
        got["s"] = s
        return s.sum((-1, -2))

    out = CEM(cfg, -torch.ones(1), torch.ones(1), 4, torch.Generator().manual_seed(2)).optimize(score)
    s = got["s"]
    elites = s[torch.topk(s.sum((-1, -2)), 5).indices]
    torch.testing.assert_close(out, elites.mean(0))


def test_cross_field_rules_are_validation_errors():
    with pytest.raises(ValidationError, match="elites"):
        CEMConfig(population=10, elites=20)
    assert CEMConfig(kind="icem", population=40, elites=10, iterations=3, population_decay=2.0).populations() == [40, 20, 20]
    with pytest.raises(ValidationError, match="ts_1"):
        PlannerConfig(propagation="ts_1", prior_propagation="ensemble_mean")


@pytest.mark.parametrize("execute", ["best", "elite_mean"])
def test_constrained_icem_mpc_reaches_the_goal_around_the_unsafe_set(execute):
    task = PointTask()
    cfg = PlannerConfig(horizon=15, particles=1, cvar_alpha=1.0, action_cost=0.0, dtype="float32", prior_constraint=False)
    cem = CEMConfig(kind="icem", population=80, elites=10, iterations=3, execute=execute, noise_beta=1.0)
    planner = MPCPlanner(task, cem, cfg, torch.Generator().manual_seed(0), members=1, device=torch.device("cpu"))
    s = torch.tensor([0.0, 0.0])
    path = [s]
    for _ in range(30):
        s = s + 0.1 * planner.plan(s, exact_step, with_prior=False)
        path.append(s)
    path = torch.stack(path)
    assert not task.unsafe(path).any()
    assert torch.linalg.norm(path[-1] - torch.tensor([1.0, 0.0])) < 0.1
