"""Propagation modes, deduplicated rows and common random numbers are the same plans for less work.

Every shortcut here is pinned to the computation it replaces: a deterministic rollout
on one row per member scores candidates exactly like the same rollout with every
particle duplicated, and the first-step shortcut (networks once per candidate) matches
running them on every row.
"""

import pytest
import torch

from casrl import RunSpec
from casrl.methods.casrl import CASRL
from casrl.methods.pets import PETS
from casrl.planning.rollout import ParticleLayout
from casrl.registry import make_task
from casrl.run import resolve_config


def _method(cls, **over):
    base = {"cem.population": 30, "cem.elites": 5, "cem.iterations": 2, "planner.horizon": 5,
            "planner.particles": 6, "ensemble.members": 3, "planner.dtype": "float32"}
    cfg = resolve_config(RunSpec(env="cartpole", method=cls.name, preset="smoke", overrides={**base, **over}))
    m = cls(cfg, make_task("cartpole"), torch.device("cpu"), 0)
    m.h_trained = True
    if hasattr(m, "g_ready"):
        m.g_ready = True
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        m.h.in_norm.std.copy_(torch.rand(m.in_dim, generator=gen) + 0.5)
        m.h.out_norm.std.copy_(torch.rand(4, generator=gen) * 0.2 + 0.05)
    m.begin_episode("adapt")
    rng = torch.Generator().manual_seed(4)
    for _ in range(12):
        obs = torch.randn(4, generator=rng)
        m.observe(obs.numpy(), (torch.rand(1, generator=rng) * 2 - 1).numpy(), (obs + 0.05 * torch.randn(4, generator=rng)).numpy(), False)
    return m


OBS = torch.tensor([0.1, 0.0, 2.8, 0.3])


def _scores(m, step_fn, with_prior, samples):
    m.dev_gen.manual_seed(21)
    with torch.no_grad():
        step = step_fn()
        return m.planner.score(OBS, step, samples, with_prior)


def _samples(pop=30, horizon=5):
    return torch.rand(pop, horizon, 1, generator=torch.Generator().manual_seed(8)) * 2 - 1


def test_member_mean_rows_deduplicate_exactly_for_pets():
    m = _method(PETS, **{"planner.learned_propagation": "member_mean", "planner.first_step_once": False})
    assert m.planner.layout.learned_per == 1  # 3 members -> 3 rows per candidate instead of 6
    dedup = _scores(m, m.h_step, False, _samples())
    m.planner.layout = ParticleLayout(30, 6, 3, learned_per=2)  # every particle its own (duplicate) row
    full = _scores(m, m.h_step, False, _samples())
    torch.testing.assert_close(dedup, full, atol=1e-5, rtol=0)


def test_prior_rows_deduplicate_for_casrl_while_latent_rows_do_not():
    over = {"planner.learned_propagation": "member_mean", "planner.prior_propagation": "member_mean",
            "planner.first_step_once": False}
    m = _method(CASRL, **over)
    assert (m.planner.layout.learned_per, m.planner.layout.prior_per) == (2, 1)  # z per particle keeps learned rows
    dedup = _scores(m, lambda: m.learned_step(m.context()), True, _samples())
    m.planner.layout = ParticleLayout(30, 6, 3, learned_per=2, prior_per=2)
    full = _scores(m, lambda: m.learned_step(m.context()), True, _samples())
    torch.testing.assert_close(dedup, full, atol=1e-5, rtol=0)


@pytest.mark.parametrize("mode", ["sampled", "member_mean"])
@pytest.mark.parametrize("clip", [None, 0.5])
def test_first_step_once_matches_every_row(mode, clip):
    """The first-step shortcut feeds g what every later step does (clipped too, with ``anp.input_clip``)."""
    over = {"planner.learned_propagation": mode, "planner.prior_propagation": mode, "anp.input_clip": clip}
    scores = []
    for once in (True, False):
        m = _method(CASRL, **over, **{"planner.first_step_once": once})
        scores.append(_scores(m, lambda: m.learned_step(m.context()), True, _samples()))
    torch.testing.assert_close(scores[0], scores[1], atol=1e-4, rtol=0)


def test_common_random_numbers_make_identical_candidates_score_identically():
    same = _samples(pop=1).expand(30, -1, -1).contiguous()
    spread = {}
    for crn in (True, False):
        m = _method(CASRL, **{"planner.common_random_numbers": crn})
        spread[crn] = float(_scores(m, lambda: m.learned_step(m.context()), True, same).std())
    assert spread[True] < 1e-4  # last-bit matmul differences only
    assert spread[False] > 100 * spread[True]


def test_ensemble_mean_rollout_is_one_trajectory_per_candidate():
    m = _method(PETS, **{"planner.learned_propagation": "ensemble_mean"})
    assert m.planner.layout.learned_per == 1
    step = m.h_step()
    state = OBS.expand(3, 4, -1).contiguous()
    with torch.no_grad():
        nxt = step.fn(state, torch.zeros(3, 4, 1), 4)
    assert torch.equal(nxt[0], nxt[1]) and torch.equal(nxt[1], nxt[2])  # every member slot holds the mean


def test_method_cross_field_rules_fail_at_resolve_time():
    with pytest.raises(ValueError, match="multiple of ensemble.members"):
        resolve_config(RunSpec(method="casrl", preset="smoke", overrides={"ensemble.members": 3}))
    with pytest.raises(ValueError, match="ensemble_mean is not defined for casrl"):
        resolve_config(RunSpec(method="casrl", preset="smoke", overrides={"planner.learned_propagation": "ensemble_mean"}))
    with pytest.raises(ValueError, match="anp.heads"):
        resolve_config(RunSpec(method="casrl", preset="smoke", overrides={"anp.heads": 3}))
    with pytest.raises(ValueError, match="cem.elites"):
        resolve_config(RunSpec(method="casrl", preset="smoke", overrides={"cem.elites": 5000}))
    # pets has no latent: ensemble_mean is fine there
    resolve_config(RunSpec(method="pets", preset="smoke", overrides={"planner.learned_propagation": "ensemble_mean"}))
