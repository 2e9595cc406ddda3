"""The job's fast paths against the straightforward computations they replaced.

g's update runs on unpadded sets (``ANP.elbo_loss_sets``, ``CASRL.g_batch``) instead of a
padded batch (``pad_sets`` + ``ANP.elbo_loss``), and the planner's context reuses each
transition's g inputs within an episode (``CASRL.context_xy``) instead of recomputing the
whole context per control step.  Both are the same maths in another float order, so they
are pinned to the old computation within float32 tolerance, on the same random draws.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from casrl import RunSpec
from casrl.buffer import Episode, pad_sets, split_context_target
from casrl.methods.casrl import CASRL
from casrl.models.anp import ANP
from casrl.models.attention import SetIndex, attend, attend_sets
from casrl.registry import make_env, make_task
from casrl.run import resolve_config


def _sets(gen: torch.Generator, sizes: list[tuple[int, int]], x_dim: int = 6, y_dim: int = 4):
    """Target sets of ``m`` rows whose context is ``n`` of them, at shuffled positions (as the prioritised split puts them)."""
    targets, rows = [], []
    for n, m in sizes:
        targets.append((torch.randn(m, x_dim, generator=gen) * 2, torch.randn(m, y_dim, generator=gen)))
        rows.append(torch.randperm(m, generator=gen)[:n])
    return targets, rows


def _padded_loss(model: ANP, targets, rows, seed: int):
    """The old update's loss: context and targets gathered, padded to the largest set, masked."""
    Xc, Yc, Mc = pad_sets([t[0][r] for t, r in zip(targets, rows)], [t[1][r] for t, r in zip(targets, rows)])
    Xt, Yt, Mt = pad_sets([t[0] for t in targets], [t[1] for t in targets])
    return model.elbo_loss(Xc, Yc, Xt, Yt, Mc, Mt, generator=torch.Generator().manual_seed(seed))


def _loss_and_grads(model: ANP, fn):
    model.zero_grad(set_to_none=True)
    loss, info = fn()
    loss.backward()
    return loss.detach(), info, {n: p.grad.clone() for n, p in model.named_parameters()}


@pytest.mark.parametrize("self_attention", [True, False])
def test_unpadded_elbo_is_the_padded_elbo(self_attention):
    """Sets of very different sizes (1 to 230 points), an empty context and an empty target set among them."""
    torch.manual_seed(0)
    model = ANP(6, 4, hidden=(32, 32), latent_dim=8, det_dim=8, heads=2, self_attention=self_attention)
    gen = torch.Generator().manual_seed(1)
    targets, rows = _sets(gen, [(1, 40), (180, 230), (60, 110), (0, 5), (0, 0), (17, 17)])
    ref_loss, ref_info, ref_grads = _loss_and_grads(model, lambda: _padded_loss(model, targets, rows, 3))
    loss, info, grads = _loss_and_grads(
        model, lambda: model.elbo_loss_sets(targets, rows, generator=torch.Generator().manual_seed(3))
    )
    torch.testing.assert_close(loss, ref_loss, rtol=1e-5, atol=1e-6)
    assert info["nll"] == pytest.approx(ref_info["nll"], rel=1e-5)
    assert info["kl"] == pytest.approx(ref_info["kl"], rel=1e-4, abs=1e-7)
    scale = max(float(g.abs().max()) for g in ref_grads.values())
    for name, g in ref_grads.items():
        # w_k's bias has a zero gradient in exact arithmetic (a shift common to all keys), so only rounding is left
        torch.testing.assert_close(grads[name], g, rtol=1e-4, atol=1e-5 * scale, msg=name)


def test_unpadded_elbo_draws_the_same_latents():
    """One posterior draw per set from the generator, as the padded loss draws: the loss follows the seed."""
    torch.manual_seed(0)
    model = ANP(6, 4, hidden=(16,), latent_dim=4, det_dim=4, heads=2)
    targets, rows = _sets(torch.Generator().manual_seed(2), [(5, 9), (3, 12)])
    with torch.no_grad():
        a = [model.elbo_loss_sets(targets, rows, generator=torch.Generator().manual_seed(s))[0] for s in (7, 8)]
        b = [_padded_loss(model, targets, rows, s)[0] for s in (7, 8)]
    assert not torch.equal(a[0], a[1])  # the draw matters, so agreeing below means the same draw
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6)


def test_attention_on_sets_is_the_masked_attention():
    gen = torch.Generator().manual_seed(4)
    sizes = [7, 1, 0, 30]
    q = torch.randn(2, sum(sizes), 3, generator=gen)
    k = torch.randn(2, sum(sizes), 3, generator=gen) * 0.5
    v = torch.randn(2, sum(sizes), 5, generator=gen)
    out = attend_sets(q, k, v, SetIndex.of(sizes), scale=1.0)
    n = max(sizes)
    for i, (qi, ki, vi) in enumerate(zip(q.split(sizes, 1), k.split(sizes, 1), v.split(sizes, 1))):
        pad = lambda t: torch.nn.functional.pad(t, (0, 0, 0, n - t.shape[1]))[None]  # noqa: E731
        mask = (torch.arange(n) < sizes[i])[None]
        ref = attend(pad(qi), pad(ki), pad(vi), mask)[0, :, : sizes[i]]
        torch.testing.assert_close(out.split(sizes, 1)[i], ref, rtol=1e-5, atol=1e-6)


def test_set_index_sums_and_rows():
    sets = SetIndex.of([2, 0, 3])
    rows = torch.arange(5.0)[:, None].expand(5, 2)
    assert sets.sums(rows).tolist() == [[1.0, 1.0], [0.0, 0.0], [9.0, 9.0]]
    assert sets.rows_of(torch.tensor([10.0, 20.0, 30.0])).tolist() == [10.0, 10.0, 30.0, 30.0, 30.0]


def _casrl(seed: int = 0, **overrides) -> CASRL:
    spec = RunSpec(env="cartpole", method="casrl", seed=seed, preset="smoke", overrides=overrides)
    return CASRL(resolve_config(spec), make_task("cartpole"), torch.device("cpu"), seed)


def _episode(m: CASRL, gen: torch.Generator, steps: int, unsafe_frac: float) -> Episode:
    """An episode with g's cached inputs and targets at the method's sizes (their values do not matter here)."""
    d = m.task.obs_dim
    ep = Episode(torch.randn(steps, d, generator=gen), torch.randn(steps, 1, generator=gen),
                 torch.randn(steps, d, generator=gen), torch.rand(steps, generator=gen) < unsafe_frac)
    ep.extras["x"], ep.extras["y"] = torch.randn(steps, m.in_dim, generator=gen), torch.randn(steps, d, generator=gen)
    return ep


@pytest.mark.parametrize("prioritized", [True, False])
def test_g_batch_is_the_padded_batch_of_the_old_update(prioritized):
    """Same picks and splits from the generator in the same order, and the same loss as the padded update."""
    m = _casrl(**{"anp.prioritized": prioritized, "anp.batch_episodes": 6, "anp.max_context": 40})
    gen = torch.Generator().manual_seed(5)
    episodes = [_episode(m, gen, 60, 0.1), _episode(m, gen, 8, 0.9), _episode(m, gen, 30, 0.0), _episode(m, gen, 3, 1.0)]
    state = m.generator.get_state()
    targets, rows = m.g_batch(episodes)
    after = m.generator.get_state()
    # the old update's batch, built from the same generator state
    m.generator.set_state(state)
    ac = m.cfg.anp
    xc, yc, xt, yt = [], [], [], []
    for i in torch.randint(len(episodes), (ac.batch_episodes,), generator=m.generator).tolist():
        ep = episodes[i]
        ci, ti = split_context_target(ep.unsafe, m.generator, ac.max_context, ac.extra_targets, ac.prioritized)
        xc.append(ep.extras["x"][ci]), yc.append(ep.extras["y"][ci])
        xt.append(ep.extras["x"][ti]), yt.append(ep.extras["y"][ti])
    assert torch.equal(m.generator.get_state(), after)
    for (x, y), r, x_c, y_c, x_t, y_t in zip(targets, rows, xc, yc, xt, yt):
        assert torch.equal(x, x_t) and torch.equal(y, y_t)
        assert torch.equal(x[r], x_c) and torch.equal(y[r], y_c)
    Xc, Yc, Mc = pad_sets(xc, yc)
    Xt, Yt, Mt = pad_sets(xt, yt)
    with torch.no_grad():
        ref, _ = m.g.elbo_loss(Xc, Yc, Xt, Yt, Mc, Mt, generator=torch.Generator().manual_seed(0))
        new, _ = m.g.elbo_loss_sets(targets, rows, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(new, ref, rtol=1e-5, atol=1e-6)


def test_train_g_follows_the_padded_update():
    """A few Adam steps on each path from the same state end at the same weights (to float32 rounding)."""
    gen = torch.Generator().manual_seed(6)
    new, old = _casrl(), _casrl()
    episodes = [_episode(new, gen, 40, 0.05) for _ in range(3)]
    new.train_g(episodes, 4)
    ac = old.cfg.anp
    for _ in range(4):  # the update as it was before the unpadded path
        picks = torch.randint(len(episodes), (ac.batch_episodes,), generator=old.generator)
        xc, yc, xt, yt = [], [], [], []
        for i in picks.tolist():
            ep = episodes[i]
            ci, ti = split_context_target(ep.unsafe, old.generator, ac.max_context, ac.extra_targets, ac.prioritized)
            xc.append(ep.extras["x"][ci]), yc.append(ep.extras["y"][ci])
            xt.append(ep.extras["x"][ti]), yt.append(ep.extras["y"][ti])
        (Xc, Yc, Mc), (Xt, Yt, Mt) = pad_sets(xc, yc), pad_sets(xt, yt)
        loss, _ = old.g.elbo_loss(Xc, Yc, Xt, Yt, Mc, Mt, generator=old.dev_gen)
        old.g_opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(old.g.parameters(), 10.0)
        old.g_opt.step()
    for (name, p), q in zip(new.g.named_parameters(), old.g.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-5, msg=name)
    assert any(not torch.equal(p, q) for p, q in zip(new.g.parameters(), _casrl().g.parameters()))  # it did train


def test_context_rows_are_computed_once_and_match_the_whole_context():
    """The cached rows equal g_xy on the last n transitions, also after the context window starts sliding."""
    m = _casrl(**{"planner.context_size": 7})
    m.h_trained = True  # h's (untrained) weights give a real, non-identity prediction
    env = make_env("cartpole", 30)
    obs, _ = env.reset(seed=0)
    m.begin_episode("adapt")
    rng = np.random.default_rng(0)
    for t in range(12):
        act = rng.uniform(-1, 1, size=1).astype(np.float32)
        nxt, *_ = env.step(act)
        m.observe(obs, act, nxt, False)
        obs = nxt
        if t % 3 == 0 or t > 8:
            x, y = m.context_xy(7)
            x0, y0 = m.g_xy(*m.recent_context(7))
            torch.testing.assert_close(x, x0, rtol=1e-6, atol=1e-6)
            torch.testing.assert_close(y, y0, rtol=1e-5, atol=1e-5)
    assert m._ctx_x.shape[0] == 12  # every transition once
    m.begin_episode("adapt")
    assert m.context_xy(7) is None  # a new episode starts with no context
