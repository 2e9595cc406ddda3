"""``anp.evidence_gate``: g's mean residual scaled by how wrong the episode shows h to be.

What must hold: the weight is the shrinkage ``max(0, 1 - r_pre / r_ctx)`` (1 with no context);
the metric's causal weights are the planner's weight on each transition's own context; a
fully gated g rolls out exactly h, an open gate exactly the ungated h + g; and the gate is
refused where there is no T_pre to compare with.
"""

import pytest
import torch

from casrl import RunSpec
from casrl.run import resolve_config
from tiny_study import TINY_STUDY, trained

TINY = {**TINY_STUDY, "anp.evidence_gate": True}


@pytest.fixture(scope="module")
def gated():
    """CASRL with the gate after pre-training and one adaptive episode, with that episode."""
    spec = RunSpec(env="cartpole", method="casrl", seed=5, preset="study", overrides=TINY, threads=1)
    method, _, _, _ = trained(spec, stop=lambda plan: plan.phase == "adapt")
    return method, method.replay.episodes[-1]  # the adaptive episode (T_pre stays out of g's replay here)


def test_the_weight_is_the_shrinkage_of_the_episode_residual(gated):
    method, _ = gated
    r_pre = float(method.residual_ref())
    assert r_pre > 0
    obs_dim = method.task.obs_dim
    assert float(method.evidence_weight(None)) == 1.0
    assert float(method.evidence_weight(torch.zeros(0, obs_dim))) == 1.0
    for k in (0.25, 1.0, 4.0, 100.0):
        y = torch.full((7, obs_dim), (k * r_pre) ** 0.5)  # mean squared residual k * r_pre
        assert float(method.evidence_weight(y)) == pytest.approx(max(0.0, 1 - 1 / k), abs=1e-5)


def test_the_metric_gates_each_transition_by_its_own_causal_context(gated):
    method, episode = gated
    _, y = method.g_xy(episode.obs, episode.act, episode.next_obs)
    n = 5  # shorter than the episode, so the window slides
    w = method.causal_evidence_weights(y, n)
    assert w.shape == (len(episode),)
    assert float(w[0]) == 1.0  # nothing seen yet: the paper's ungated g
    for t in range(1, len(episode)):
        assert float(w[t]) == pytest.approx(float(method.evidence_weight(y[max(0, t - n):t])), abs=1e-6), t
    # every episode's record says how much of g the gate let through
    full = method.causal_evidence_weights(y, method.cfg.planner.context_size)
    assert method.component_errors(episode)["evidence_w"] == pytest.approx(float(full.mean()))


def _steps_on_rows(method, r_pre):
    """The learned step of one control step, with the gate's reference forced, on fixed rows."""
    method._r_pre = torch.tensor(r_pre)
    layout = method.planner.layout
    E, per = layout.members, layout.learned_per
    m = per * 4
    gen = torch.Generator().manual_seed(0)
    both = torch.randn(E, 2 * m, method.task.obs_dim, generator=gen) * 0.3
    act = torch.rand(E, 2 * m, method.task.act_dim, generator=gen) * 2 - 1
    method.dev_gen.manual_seed(11)  # the same z draws for every variant
    step = method.learned_step(method.context())
    return step.fn(both, act, m), method.h_step().fn(both, act, m), m


def test_a_closed_gate_rolls_out_h_and_an_open_one_the_ungated_model(gated):
    method, episode = gated
    method.reset_context()
    for t in range(len(episode)):  # the adaptive episode as the current context
        method.observe(episode.obs[t].numpy(), episode.act[t].numpy(), episode.next_obs[t].numpy(), bool(episode.unsafe[t]))
    saved = method._r_pre
    try:
        closed, h_alone, m = _steps_on_rows(method, 1e30)  # h is "right" on any context: w = 0
        torch.testing.assert_close(closed, h_alone, rtol=0, atol=0)
        opened, _, _ = _steps_on_rows(method, 0.0)  # w = 1
        method.cfg.anp.evidence_gate = False
        try:
            ungated, _, _ = _steps_on_rows(method, 0.0)
        finally:
            method.cfg.anp.evidence_gate = True
        torch.testing.assert_close(opened, ungated, rtol=0, atol=0)
        assert not torch.equal(opened[:, :m], h_alone[:, :m])  # g does correct h on the learned rows
        torch.testing.assert_close(opened[:, m:], h_alone[:, m:], rtol=0, atol=0)  # and never the prior rows
    finally:
        method._r_pre = saved
        method.reset_context()


def test_the_gate_is_refused_without_pre_training():
    spec = RunSpec(env="cartpole", method="casrl-no-pretrain", seed=0, preset="smoke",
                   overrides={"anp.evidence_gate": True})
    with pytest.raises(ValueError, match="anp.evidence_gate"):
        resolve_config(spec)


def test_the_gate_off_leaves_the_configuration_as_before():
    spec = RunSpec(env="cartpole", method="casrl", seed=0, preset="study")
    assert "evidence_gate" not in resolve_config(spec).model_dump(mode="json")["anp"]
