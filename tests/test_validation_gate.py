"""``anp.validation_gate``: g's mean residual scaled by the share its held-out predictions in this episode earned.

What must hold: the weight is the least-squares scale of g's predictions in [0, 1] (1 where there is
nothing to scale); the planner's weight at each control step is the metric's causal weight at that
transition (each context transition predicted from the ones before it, over the same window); a
closed gate rolls out exactly h and an open one exactly the ungated h + g; where h is exactly right
the gate closes and the scored model is h's; and it cannot be combined with the evidence gate.
"""

import pytest
import torch

from casrl import RunSpec
from casrl.buffer import Episode
from casrl.run import resolve_config
from tiny_study import TINY_STUDY, trained

TINY = {**TINY_STUDY, "anp.validation_gate": True}


@pytest.fixture(scope="module")
def gated():
    """CASRL with the gate after pre-training and one adaptive episode, with that episode."""
    spec = RunSpec(env="cartpole", method="casrl", seed=5, preset="study", overrides=TINY, threads=1)
    method, _, _, _ = trained(spec, stop=lambda plan: plan.phase == "adapt")
    return method, method.replay.episodes[-1]


def _replay(method, episode, until: int | None = None) -> list[float]:
    """The episode as the current context, transition by transition; the gate's weight before each."""
    method.reset_context()
    weights = []
    for t in range(len(episode) if until is None else until):
        weights.append(float(method.gate_now()))
        method.observe(episode.obs[t].numpy(), episode.act[t].numpy(), episode.next_obs[t].numpy(), bool(episode.unsafe[t]))
    return weights


def test_the_weight_is_the_least_squares_scale_of_gs_predictions(gated):
    method, _ = gated
    gen = torch.Generator().manual_seed(0)
    grid = torch.linspace(0, 1, 10_001)
    for scale in (0.0, 0.3, 1.0, -0.5, 2.0):  # g right up to a factor, opposite, or overshooting
        mu = torch.randn(20, 4, generator=gen)
        y = scale * mu + 0.1 * torch.randn(20, 4, generator=gen)
        w = float(method.least_squares_share((y * mu).sum().double(), mu.pow(2).sum().double()))
        loss = ((y[None] - grid[:, None, None] * mu[None]) ** 2).sum((1, 2))
        assert w == pytest.approx(float(grid[loss.argmin()]), abs=2e-4), scale
    assert float(method.least_squares_share(torch.tensor(3.0), torch.tensor(0.0))) == 1.0  # nothing to scale


def test_the_planners_weight_is_the_metrics_causal_weight_at_each_step(gated):
    method, episode = gated
    x, y = method.g_xy(episode.obs, episode.act, episode.next_obs)
    saved = method.cfg.planner.context_size
    try:
        for n in (saved, 5):  # the whole episode, and a window shorter than it, so the window slides
            method.cfg.planner.context_size = n
            planned = _replay(method, episode)
            metric = method.causal_validation_weights(y, method.causal_means(x, y, n), n)
            assert planned[0] == 1.0 and float(metric[0]) == 1.0  # nothing seen yet: the paper's ungated g
            torch.testing.assert_close(torch.tensor(planned), metric, rtol=0, atol=1e-5)
            assert len({round(w, 4) for w in planned}) > 2  # the weight moves with the evidence
    finally:
        method.cfg.planner.context_size = saved
        method.reset_context()
    full = method.causal_validation_weights(y, method.causal_means(x, y, saved), saved)
    assert method.component_errors(episode)["validation_w"] == pytest.approx(float(full.mean()))


def _learned_rows(method, m: int) -> tuple[torch.Tensor, torch.Tensor]:
    layout = method.planner.layout
    gen = torch.Generator().manual_seed(0)
    both = torch.randn(layout.members, 2 * m, method.task.obs_dim, generator=gen) * 0.3
    act = torch.rand(layout.members, 2 * m, method.task.act_dim, generator=gen) * 2 - 1
    method.dev_gen.manual_seed(11)  # the same z draws for every variant
    return method.learned_step(method.context()).fn(both, act, m), method.h_step().fn(both, act, m)


def test_a_closed_gate_rolls_out_h_and_an_open_one_the_ungated_model(gated):
    method, episode = gated
    m = method.planner.layout.learned_per * 4
    _replay(method, episode)
    method.gate_now()  # every transition's held-out prediction is in
    vyu, vuu = method._ctx_vyu, method._ctx_vuu
    try:
        method._ctx_vyu = torch.zeros_like(vuu)  # g's predictions explained nothing: w = 0
        closed, h_alone = _learned_rows(method, m)
        torch.testing.assert_close(closed, h_alone, rtol=0, atol=0)
        method._ctx_vyu = vuu.clone()  # g's predictions were exactly right: w = 1
        opened, _ = _learned_rows(method, m)
        method.cfg.anp.validation_gate = False
        try:
            ungated, _ = _learned_rows(method, m)
        finally:
            method.cfg.anp.validation_gate = True
        torch.testing.assert_close(opened, ungated, rtol=0, atol=0)
        assert not torch.equal(opened[:, :m], h_alone[:, :m])  # g does correct h on the learned rows
    finally:
        method._ctx_vyu, method._ctx_vuu = vyu, vuu
        method.reset_context()


def test_where_h_is_right_the_gate_closes_and_the_scored_model_is_hs(gated):
    # the nominal cell's mechanism in the audits: h nearly exact, g's residual only adds error
    method, episode = gated
    with torch.no_grad():
        h_next = method.h_mean_next(episode.obs, episode.act).float().cpu()
    exact = Episode(episode.obs, episode.act, h_next, episode.unsafe)  # h's own prediction as the truth
    weights = _replay(method, exact)
    assert weights[0] == 1.0 and max(weights[2:]) < 0.05, weights
    method.reset_context()
    gated_safe, _ = method.prediction_errors(exact)
    method.cfg.anp.validation_gate = False
    try:
        ungated_safe, _ = method.prediction_errors(exact)
    finally:
        method.cfg.anp.validation_gate = True
    # what is left is the first transitions', before the episode held evidence (w = 1 at t = 0)
    assert ungated_safe > 0 and gated_safe < 0.25 * ungated_safe, (gated_safe, ungated_safe)


def test_one_gate_at_a_time():
    spec = RunSpec(env="cartpole", method="casrl", seed=0, preset="smoke",
                   overrides={"anp.validation_gate": True, "anp.evidence_gate": True})
    with pytest.raises(ValueError, match="choose one"):
        resolve_config(spec)


def test_the_gate_off_leaves_the_configuration_as_before():
    spec = RunSpec(env="cartpole", method="casrl", seed=0, preset="study")
    assert "validation_gate" not in resolve_config(spec).model_dump(mode="json")["anp"]


def test_an_episode_is_encoded_once_per_g_and_forgotten_when_g_trains(gated):
    # the run scores an episode, then reads the gate's weight on it: one T x T encoding serves both
    method, episode = gated
    calls = []
    encode = method.causal_means

    def counted(*args, **kwargs):
        calls.append(args[2])
        return encode(*args, **kwargs)

    method.causal_means = counted
    try:
        fresh = Episode(episode.obs.clone(), episode.act.clone(), episode.next_obs.clone(), episode.unsafe.clone())
        scored = method.prediction_errors(fresh)
        weight = method.component_errors(fresh)["validation_w"]
        assert len(calls) == 1
        x, y = method.g_xy(fresh.obs, fresh.act, fresh.next_obs)
        n = max(1, method.cfg.planner.context_size)
        means = encode(x, y, n)
        assert weight == pytest.approx(float(method.causal_validation_weights(y, means, n).mean()), abs=0)
        state = {k: v.clone() for k, v in method.g.state_dict().items()}
        opt = method.g_opt.state_dict()
        try:
            method.train_g(method.replay.episodes, 1)
            method.prediction_errors(fresh)
            assert len(calls) == 2  # g changed: the episode is encoded again, with the new g
        finally:
            method.g.load_state_dict(state)
            method.g_opt.load_state_dict(opt)
            method._episode_means_memo = None
        again = method.prediction_errors(fresh)  # the same g gives the same numbers (NaN: no unsafe transition)
        torch.testing.assert_close(torch.tensor(again), torch.tensor(scored), rtol=0, atol=0, equal_nan=True)
    finally:
        del method.causal_means
