"""The planner's fast paths against the straightforward computations they replace.

float32 fast paths run the same ops as the reference on weights laid out for MKL's
faster kernels, so they are checked to the last bits (1e-6); bf16 paths are checked against float32 with bf16-sized
tolerances (~3 significant digits per activation).
"""

import pytest
import torch

from casrl import RunSpec
from casrl.envs.task import TaskSpec
from casrl.methods.casrl import CASRL
from casrl.models.anp import ANP
from casrl.models.planning_decoder import PlanningDecoder
from casrl.models.ensemble import GaussianEnsemble, fused_linear_available
from casrl.planning.cem import CEMConfig
from casrl.planning.mpc import MPCPlanner, PlannerConfig, keep_freed_memory_in_heap
from casrl.planning.rollout import JointStep, ParticleLayout, sample_trajectories
from casrl.registry import make_task
from casrl.run import resolve_config

BF16 = torch.bfloat16


def _fitted_ensemble(activation: str = "silu", members: int = 3) -> GaussianEnsemble:
    torch.manual_seed(0)
    model = GaussianEnsemble(4, 3, members=members, hidden=(32, 32), activation=activation)
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(200, 4, generator=gen) * torch.tensor([0.5, 2.0, 1.0, 3.0]) + 1.0
    model.in_norm.fit(x)
    model.out_norm.fit(torch.randn(200, 3, generator=gen) * 0.1)
    with torch.no_grad():
        model.max_logvar.fill_(0.3), model.min_logvar.fill_(-3.0)
    return model


@pytest.mark.parametrize("activation", ["silu", "relu", "tanh"])
def test_ensemble_view_float32_is_forward_normalized_to_rounding(activation):
    """The view's weight layout picks MKL's faster kernels, whose sums may round differently (last bits only)."""
    model = _fitted_ensemble(activation)
    x = torch.randn(3, 57, 4, generator=torch.Generator().manual_seed(2)) * 2
    with torch.no_grad():
        ref_mean, ref_logvar = model.forward_normalized(x)
        mean, logvar = model.planning_view(torch.float32)(x)
    torch.testing.assert_close(mean, ref_mean, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(logvar, ref_logvar, rtol=1e-6, atol=1e-6)
    assert mean.is_contiguous() and logvar.is_contiguous()


def test_ensemble_view_is_a_snapshot():
    """The view holds copies: training the model afterwards does not change a control step's plan midway."""
    model = _fitted_ensemble()
    x = torch.randn(3, 9, 4, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        view = model.planning_view(torch.float32)
        before = view(x)
        for p in model.parameters():
            p.add_(1.0)
        after = view(x)
    assert torch.equal(before[0], after[0]) and torch.equal(before[1], after[1])


def test_ensemble_view_bf16_is_close_to_float32():
    model = _fitted_ensemble()
    x = torch.randn(3, 500, 4, generator=torch.Generator().manual_seed(3)) * 2
    with torch.no_grad():
        ref_mean, ref_logvar = model.forward_normalized(x)
        mean, logvar = model.planning_view(BF16)(x)
    assert mean.dtype == logvar.dtype == torch.float32
    # outputs are O(1) standardised units; bf16 rounds each activation to 3 digits
    assert float((mean - ref_mean).abs().max()) < 0.03
    assert float((logvar - ref_logvar).abs().max()) < 0.03
    assert float((mean - ref_mean).abs().mean()) < 0.005


def _anp_and_context(seed: int = 0, heads: int = 2, scale: float = 1.0):
    torch.manual_seed(seed)
    model = ANP(x_dim=6, y_dim=4, hidden=(32, 32), heads=heads).eval()
    if scale != 1.0:  # large queries and keys: exercises the max-shift fallback of the attention
        with torch.no_grad():
            model.w_q.weight.mul_(scale), model.w_k.weight.mul_(scale)
    gen = torch.Generator().manual_seed(seed + 1)
    ctx_x, ctx_y = torch.randn(1, 40, 6, generator=gen), torch.randn(1, 40, 4, generator=gen)
    x_t = torch.randn(1, 300, 6, generator=gen)
    with torch.no_grad():
        ctx = model.encode(ctx_x, ctx_y)
        z = model.sample_z(ctx, 300, generator=gen)
    return model, ctx, x_t, z


@pytest.mark.parametrize("scale", [1.0, 40.0])
def test_planning_decoder_float32_matches_decode(scale):
    model, ctx, x_t, z = _anp_and_context(scale=scale)
    dec = model.planning_decoder(ctx, z, torch.float32)
    with torch.no_grad():
        ref_mean, ref_sigma = model.decode(ctx, x_t, z)
        q = dec.queries(x_t[0])
        if scale > 1.0:
            c = q.view(300, 2, -1).norm(dim=-1) * dec.key_norm_max
            assert float(c.max()) > 30.0  # really the fallback branch
    mean, sigma = dec(x_t[0])
    torch.testing.assert_close(mean, ref_mean[0], atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(sigma, ref_sigma[0], atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("scale", [1.0, 40.0])
def test_device_attention_needs_no_host_read_and_matches_the_cpu_path(scale):
    """Accelerators (and a compiled step) take ``attend_softmax``, which reads nothing back to
    the host; on the CPU it must give the bound-shifted path's answer, in both of its branches."""
    model, ctx, x_t, z = _anp_and_context(scale=scale)
    dec = model.planning_decoder(ctx, z, torch.float32)
    with torch.no_grad():
        q = dec.queries(x_t[0])
        cpu_path = dec.attend(q)
        device_path = dec.attend_softmax(q.view(q.shape[0], model.heads, model.dk))
    torch.testing.assert_close(device_path, cpu_path, atol=1e-6, rtol=1e-5)


def test_planning_decoder_bf16_close_and_block_split_invisible(monkeypatch):
    model, ctx, x_t, z = _anp_and_context(heads=4)
    with torch.no_grad():
        ref_mean, ref_sigma = model.decode(ctx, x_t, z)
    mean, sigma = model.planning_decoder(ctx, z, BF16)(x_t[0])
    assert mean.dtype == sigma.dtype == torch.float32
    assert float((mean - ref_mean[0]).abs().max()) < 0.03
    assert float((sigma - ref_sigma[0]).abs().max()) < 0.03
    # row blocks of the attention (here 7 rows each, a ragged last block) change nothing
    whole = model.planning_decoder(ctx, z, torch.float32)
    blocked = model.planning_decoder(ctx, z, torch.float32)
    blocked.block = 7
    torch.testing.assert_close(blocked(x_t[0])[0], whole(x_t[0])[0], atol=1e-6, rtol=1e-6)


def test_planning_decoder_empty_and_masked_contexts_fall_back_exactly():
    model, _, x_t, z = _anp_and_context()
    empty = model.encode(torch.zeros(1, 0, 6), torch.zeros(1, 0, 4))
    with torch.no_grad():
        ref = model.decode(empty, x_t, z)
    out = model.planning_decoder(empty, z, torch.float32)(x_t[0])
    torch.testing.assert_close(out[0], ref[0][0], atol=1e-6, rtol=1e-6)
    gen = torch.Generator().manual_seed(9)
    mask = torch.arange(40)[None] < 25
    masked = model.encode(torch.randn(1, 40, 6, generator=gen), torch.randn(1, 40, 4, generator=gen), mask)
    dec = model.planning_decoder(masked, z, torch.float32)
    assert dec.generic
    with torch.no_grad():
        ref = model.decode(masked, x_t, z)
    assert torch.equal(dec(x_t[0])[0], ref[0][0])
    with pytest.raises(ValueError):
        dec(x_t[0, :10])


class _PointTask(TaskSpec):
    name, obs_dim, act_dim, episode_steps, max_abs_reward = "point", 2, 2, 10, 2.0

    _low, _high = -torch.ones(2), torch.ones(2)

    def reward(self, obs, act, next_obs):
        return -torch.linalg.norm(next_obs, dim=-1) + 0.01 * obs[..., 0]

    def unsafe(self, obs):
        return obs[..., 0] > 0.3


def _joint_and_plain(layout: ParticleLayout):
    """The same member-dependent step as a JointStep and as a plain StepFn."""
    gain = 0.1 * (1 + torch.arange(layout.members, dtype=torch.float32)).view(-1, 1, 1)

    def joint(both, act, m):
        nxt = both + gain * act
        nxt[:, :m] += 0.05  # learned rows drift, prior rows do not
        return nxt

    def plain(learned, prior, act):
        return learned + gain * act + 0.05, (prior + gain * act if prior is not None else None)

    return JointStep(joint), plain


@pytest.mark.parametrize("with_prior", [True, False])
@pytest.mark.parametrize("shuffle", [False, True])
def test_joint_rollout_equals_plain_rollout(with_prior, shuffle):
    layout = ParticleLayout(pop=7, particles=6, members=3)
    actions = torch.rand(7, 5, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1
    joint, plain = _joint_and_plain(layout)
    obs0 = torch.tensor([0.1, -0.2])
    rolls = [
        sample_trajectories(obs0, actions, _PointTask(), step, layout, with_prior,
                            shuffle_each_step=shuffle, generator=torch.Generator().manual_seed(5))
        for step in (joint, plain)
    ]
    a, b = rolls
    assert torch.equal(a.rewards, b.rewards) and torch.equal(a.final, b.final)
    assert torch.equal(a.unsafe, b.unsafe)
    if with_prior:
        assert torch.equal(a.prior_unsafe, b.prior_unsafe)
        assert not torch.equal(a.unsafe, a.prior_unsafe)  # the halves really differ
    else:
        assert a.prior_unsafe is None and b.prior_unsafe is None
    # a JointStep also answers the plain protocol
    learned, prior = torch.randn(3, 14, 2), torch.randn(3, 14, 2)
    act = torch.randn(3, 14, 2)
    for x, y in zip(joint(learned, prior, act), plain(learned, prior, act)):
        torch.testing.assert_close(x, y)


def _casrl(dtype: str, input_clip: float | None = None) -> CASRL:
    """A small CASRL with non-trivial normalisers and every model 'trained'."""
    over = {"cem.population": 40, "cem.elites": 5, "cem.iterations": 2, "planner.horizon": 4,
            "planner.particles": 4, "planner.dtype": dtype, "ensemble.members": 2, "anp.input_clip": input_clip}
    cfg = resolve_config(RunSpec(env="cartpole", method="casrl", preset="smoke", overrides=over))
    m = CASRL(cfg, make_task("cartpole"), torch.device("cpu"), 0)
    m.h_trained = m.g_ready = True
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        m.h.in_norm.mean.copy_(torch.randn(m.in_dim, generator=gen) * 0.2)
        m.h.in_norm.std.copy_(torch.rand(m.in_dim, generator=gen) + 0.5)
        m.h.out_norm.mean.copy_(torch.randn(4, generator=gen) * 0.01)
        m.h.out_norm.std.copy_(torch.rand(4, generator=gen) * 0.2 + 0.05)
    m.begin_episode("adapt")
    rng = torch.Generator().manual_seed(4)
    for _ in range(30):
        obs = torch.randn(4, generator=rng)
        act = torch.rand(1, generator=rng) * 2 - 1
        m.observe(obs.numpy(), act.numpy(), (obs + 0.05 * torch.randn(4, generator=rng)).numpy(), False)
    return m


def _reference_learned_step(m: CASRL, ctx):
    """The straightforward h + g step (cat of learned and prior rows, autocast networks)."""
    layout = m.planner.layout
    E, M = layout.members, layout.rows
    z = m.g.sample_z(ctx, E * M, generator=m.dev_gen)
    std = m.h.out_norm.std

    def step(learned, prior, act):
        both = torch.cat([learned, prior], 1)
        acts = torch.cat([act, act], 1)
        xn = m.h.in_norm.normalize(m.model_input(both, acts))
        with m.planner.autocast():
            mean, logvar = m.h.forward_normalized(xn)
            eps = torch.randn(mean.shape, generator=m.dev_gen)
            nxt = both + m.h.out_norm.denormalize(mean + torch.exp(0.5 * logvar) * eps)
            xg = xn if m.cfg.anp.input_clip is None else xn.clamp(-m.cfg.anp.input_clip, m.cfg.anp.input_clip)
            g_mean, g_sigma = m.g.decode(ctx, xg[:, :M].reshape(1, E * M, -1), z)
        resid = g_mean.float() + g_sigma.float() * torch.randn(g_mean.shape, generator=m.dev_gen)
        return nxt[:, :M] + resid.reshape(E, M, -1) * std, nxt[:, M:]

    return step


# float32: the attention is regrouped (keys x rows layout) and the weights are laid out for MKL, so last-bit differences only
@pytest.mark.parametrize("dtype,tol,clip", [("float32", 1e-6, None), ("bfloat16", 0.05, None), ("float32", 1e-6, 0.5)])
def test_learned_step_matches_reference_step(dtype, tol, clip):
    """With ``anp.input_clip`` g (not h) sees inputs clipped to +-clip sigmas, in the planner as in g's data."""
    m = _casrl(dtype, clip)
    if dtype == "bfloat16":
        m.planner.compute_dtype = BF16  # the small batch would resolve to float32 under "auto" anyway
    layout = m.planner.layout
    E, M = layout.members, layout.rows
    gen = torch.Generator().manual_seed(6)
    learned = torch.randn(E, M, 4, generator=gen) * 0.5
    prior = learned + 0.1 * torch.randn(E, M, 4, generator=gen)
    act = torch.rand(E, M, 1, generator=gen) * 2 - 1
    ctx = m.context()
    outs = []
    for make in (m.learned_step, lambda c: _reference_learned_step(m, c)):
        m.dev_gen.manual_seed(11)  # same draws (z, h noise, g noise) in the same order
        with torch.no_grad():
            outs.append(make(ctx)(learned, prior, act))
    (fast_l, fast_p), (ref_l, ref_p) = outs
    torch.testing.assert_close(fast_l, ref_l, atol=tol, rtol=tol)
    torch.testing.assert_close(fast_p, ref_p, atol=tol, rtol=tol)
    if clip is not None:
        x, _ = m.g_xy(*m.recent_context(m.cfg.planner.context_size))
        raw = m.h.in_norm.normalize(m.model_input(*m.recent_context(m.cfg.planner.context_size)[:2]))
        assert float(x.abs().max()) <= clip < float(raw.abs().max())  # the context g conditions on is clipped too
        m.cfg.anp.input_clip = None
        m.dev_gen.manual_seed(11)
        with torch.no_grad():
            unclipped, _ = m.learned_step(ctx)(learned, prior, act)
        assert not torch.allclose(unclipped, fast_l, atol=1e-3)  # the clip changed what g predicted


def test_h_step_float32_matches_and_plan_is_unchanged():
    m = _casrl("float32")
    layout = m.planner.layout
    E, M = layout.members, layout.rows
    gen = torch.Generator().manual_seed(7)
    learned, act = torch.randn(E, M, 4, generator=gen), torch.rand(E, M, 1, generator=gen) * 2 - 1

    def reference(learned, prior, act):
        return m.ensemble_step(learned, act)[0], None

    outs = []
    for step in (m.h_step(), reference):
        m.dev_gen.manual_seed(12)
        with torch.no_grad():
            outs.append(step(learned, None, act)[0])
    torch.testing.assert_close(outs[0], outs[1], atol=1e-6, rtol=1e-6)  # last bits: the view's weight layout
    # a whole control step: the fast JointStep and the straightforward StepFn pick the same action
    obs = torch.tensor([0.0, 0.1, 3.0, -0.2])
    actions = []
    for make in (m.learned_step, lambda c: _reference_learned_step(m, c)):
        m.dev_gen.manual_seed(13)
        m.planner.reset()
        with torch.no_grad():
            step = make(m.context())
        actions.append(m.planner.plan(obs, step, with_prior=True))
    torch.testing.assert_close(actions[0], actions[1], atol=1e-5, rtol=0)


def test_malloc_tuning_is_idempotent_and_harmless():
    first = keep_freed_memory_in_heap()
    assert keep_freed_memory_in_heap() == first
    planner = MPCPlanner(_PointTask(), CEMConfig(population=10, elites=2, iterations=1),
                         PlannerConfig(horizon=2, particles=1), torch.Generator().manual_seed(0), 1, torch.device("cpu"))
    assert planner.compute_dtype == torch.float32  # tiny batches stay in float32 under "auto"


def test_fused_kernels_are_used_only_for_bf16_on_cpu():
    assert not fused_linear_available(torch.float32, torch.device("cpu"))
    view = _fitted_ensemble().planning_view(BF16)
    assert view.fused == fused_linear_available(BF16, torch.device("cpu"))
    model, ctx, _, z = _anp_and_context()
    assert isinstance(model.planning_decoder(ctx, z, BF16), PlanningDecoder)
