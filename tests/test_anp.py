"""Attentive Neural Process: learns GP regression, and keeps the set/padding/shape
contracts the planner relies on.

All tests run single-threaded with fixed seeds, so the numbers quoted below are
reproducible on one machine (CPU kernels may differ slightly elsewhere, hence the
wide margins).
"""

from __future__ import annotations

import math

import pytest
import torch

from casrl.models.anp import ANP
from casrl.models.attention import attend


@pytest.fixture(autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _gp_pool(seed: int, n_fun: int, n: int, lengthscale: float = 0.4, noise: float = 0.02):
    """Draws of a zero-mean GP with a squared-exponential kernel (sigma_f = 1) on x ~ U[-2, 2]."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(n_fun, n, 1, generator=gen, dtype=torch.float64) * 4 - 2
    k = torch.exp(-0.5 * (x - x.transpose(1, 2)) ** 2 / lengthscale**2)
    k = k + noise**2 * torch.eye(n, dtype=torch.float64)
    y = torch.linalg.cholesky(k) @ torch.randn(n_fun, n, 1, generator=gen, dtype=torch.float64)
    return x.float(), y.float()


def _heldout_nll(model: ANP, x: torch.Tensor, y: torch.Tensor, n_ctx: int) -> float:
    """Mean predictive NLL of the held-out targets (points not in the context)."""
    with torch.no_grad():
        ll = model.log_likelihood(
            x[:, :n_ctx], y[:, :n_ctx], x[:, n_ctx:], y[:, n_ctx:], n_z=8,
            generator=torch.Generator().manual_seed(0),
        )
    return float(-ll.mean())


def test_learns_gp_regression():
    """Kim et al.'s 1-D GP task, shortened: <= 50 context points, batch 16, Adam.

    Measured here (1 thread, ~20 s): untrained 1.60, trained 0.31 after 1000 steps.
    For scale on the same held-out set: predicting N(0, 1) everywhere (ignoring the
    context) gives 1.42 and the exact GP posterior gives -1.70 (-1.13 with the
    model's 0.1 sigma floor), so the threshold 0.7 can only be met by using the
    context.  lr 5e-4 rather than 1e-3: with 1e-3 the held-out NLL spiked to ~0.7.
    """
    threshold = 0.7
    x_pool, y_pool = _gp_pool(seed=1, n_fun=1024, n=100)
    x_eval, y_eval = _gp_pool(seed=2, n_fun=128, n=70)  # held-out functions: 20 context, 50 targets

    torch.manual_seed(0)
    model = ANP(x_dim=1, y_dim=1)
    untrained = _heldout_nll(model, x_eval, y_eval, n_ctx=20)

    opt = torch.optim.Adam(model.parameters(), lr=5e-4)
    gen = torch.Generator().manual_seed(3)
    for _ in range(1000):
        n_ctx = int(torch.randint(3, 51, (1,), generator=gen))
        n_extra = int(torch.randint(2, 51, (1,), generator=gen))
        idx = torch.randint(0, x_pool.shape[0], (16,), generator=gen)
        cols = torch.randperm(x_pool.shape[1], generator=gen)[: n_ctx + n_extra]
        x, y = x_pool[idx][:, cols], y_pool[idx][:, cols]
        loss, _ = model.elbo_loss(x[:, :n_ctx], y[:, :n_ctx], x, y, generator=gen)  # targets include context
        opt.zero_grad()
        loss.backward()
        opt.step()
    trained = _heldout_nll(model, x_eval, y_eval, n_ctx=20)

    # the best context-free predictor of this form: one Gaussian fitted to all held-out targets
    targets = y_eval[:, 20:]
    context_free = float(-torch.distributions.Normal(targets.mean(), targets.std()).log_prob(targets).mean())

    print(f"held-out NLL: untrained {untrained:.3f}, context-free {context_free:.3f}, trained {trained:.3f}, threshold {threshold}")
    assert context_free > threshold + 0.5  # the threshold cannot be met without using the context
    assert untrained > threshold + 0.5
    assert trained < threshold


def _model(x_dim: int = 3, y_dim: int = 2, seed: int = 0) -> ANP:
    torch.manual_seed(seed)
    return ANP(x_dim, y_dim, hidden=(32, 32)).eval()


def test_attention_matches_softmax_definition():
    """Both branches of the fast attention equal softmax(q k^T) v over the real keys."""
    gen = torch.Generator().manual_seed(0)
    q = torch.randn(2, 4, 7, 2, generator=gen)
    k = torch.randn(2, 4, 5, 2, generator=gen)
    v = torch.randn(2, 4, 5, 2, generator=gen)
    mask = torch.tensor([[True, True, False, True, False], [False] * 5])
    for scale in (0.5, 40.0):  # 40: |q||k| beyond the shift bound -> max-shift branch
        ref = torch.softmax((scale * q[:1]) @ k[:1, :, [0, 1, 3]].transpose(-1, -2), -1) @ v[:1, :, [0, 1, 3]]
        out = attend(scale * q, k, v, mask)
        torch.testing.assert_close(out[:1], ref, atol=1e-5, rtol=1e-5)
        assert torch.equal(out[1], torch.zeros_like(out[1]))  # no real key -> 0
        full = torch.softmax((scale * q) @ k.transpose(-1, -2), -1) @ v
        torch.testing.assert_close(attend(scale * q, k, v, None), full, atol=1e-5, rtol=1e-5)


def test_batch_padding_and_empty_context():
    model = _model()
    gen = torch.Generator().manual_seed(1)
    sizes = [5, 12, 0]
    nc, nt = max(sizes), 9
    x_t = torch.randn(3, nt, 3, generator=gen)
    z = torch.randn(3, nt, model.latent_dim, generator=gen)
    x_c = torch.full((3, nc, 3), float("nan"))  # garbage under the mask, NaN included
    y_c = torch.randn(3, nc, 2, generator=gen) * 1e6
    mask = torch.zeros(3, nc, dtype=torch.bool)
    per_row = []
    with torch.no_grad():
        for i, n in enumerate(sizes):
            xi, yi = torch.randn(1, n, 3, generator=gen), torch.randn(1, n, 2, generator=gen)
            x_c[i, :n], y_c[i, :n], mask[i, :n] = xi[0], yi[0], True
            ctx_i = model.encode(xi, yi)
            per_row.append((ctx_i, model.decode(ctx_i, x_t[i : i + 1], z[i : i + 1])))
        ctx = model.encode(x_c, y_c, mask)
        mean, sigma = model.decode(ctx, x_t, z)

    assert mean.shape == sigma.shape == (3, nt, 2)
    assert ctx.keys.shape == (3, model.heads, nc, model.det_dim // model.heads)
    assert per_row[2][0].empty and not ctx.empty
    for i, (ctx_i, (m_i, s_i)) in enumerate(per_row):
        torch.testing.assert_close(mean[i : i + 1], m_i, atol=1e-5, rtol=0)
        torch.testing.assert_close(sigma[i : i + 1], s_i, atol=1e-5, rtol=0)
        torch.testing.assert_close(ctx.prior_mu[i : i + 1], ctx_i.prior_mu, atol=1e-5, rtol=0)
        torch.testing.assert_close(ctx.prior_sigma[i : i + 1], ctx_i.prior_sigma, atol=1e-5, rtol=0)

    # The empty context: prior N(0, I) and a zero deterministic representation.
    empty = per_row[2][0]
    assert torch.equal(empty.prior_mu, torch.zeros(1, model.latent_dim))
    assert torch.equal(empty.prior_sigma, torch.ones(1, model.latent_dim))
    with torch.no_grad():
        raw = model.decoder(torch.cat([torch.zeros(1, nt, model.det_dim), z[2:], x_t[2:]], -1))
    torch.testing.assert_close(per_row[2][1][0], raw[..., :2])
    assert (per_row[2][1][1] >= 0.1).all()

    # An all-True mask is the same as no mask.
    with torch.no_grad():
        full = model.encode(x_c[1:2, :12], y_c[1:2, :12], torch.ones(1, 12, dtype=torch.bool))
        torch.testing.assert_close(model.decode(full, x_t[1:2], z[1:2])[0], per_row[1][1][0])


def test_context_is_a_set():
    model = _model()
    gen = torch.Generator().manual_seed(2)
    x_c, y_c = torch.randn(2, 30, 3, generator=gen), torch.randn(2, 30, 2, generator=gen)
    x_t, z = torch.randn(2, 11, 3, generator=gen), torch.randn(2, 11, model.latent_dim, generator=gen)
    perm = torch.randperm(30, generator=gen)
    with torch.no_grad():
        a, b = model.encode(x_c, y_c), model.encode(x_c[:, perm], y_c[:, perm])
        for out_a, out_b in zip(model.decode(a, x_t, z), model.decode(b, x_t, z)):
            torch.testing.assert_close(out_a, out_b, atol=1e-5, rtol=0)
    torch.testing.assert_close(a.prior_mu, b.prior_mu, atol=1e-5, rtol=0)
    torch.testing.assert_close(a.prior_sigma, b.prior_sigma, atol=1e-5, rtol=0)


def test_planner_shape_fp32_and_bf16():
    """B = 1, 200 context points, 10,000 rows (population 500 x 20 particles)."""
    torch.manual_seed(0)
    model = ANP(x_dim=6, y_dim=4).eval()  # the paper's widths
    gen = torch.Generator().manual_seed(4)
    ctx_x, ctx_y = torch.randn(1, 200, 6, generator=gen), torch.randn(1, 200, 4, generator=gen)
    x_t = torch.randn(1, 10_000, 6, generator=gen)
    with torch.no_grad():
        ctx = model.encode(ctx_x, ctx_y)
        z = model.sample_z(ctx, 10_000, generator=gen)
        mean, sigma = model.decode(ctx, x_t, z)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            mean16, sigma16 = model.decode(ctx, x_t, z)
        # rows are independent: a B = 1 context serves x_t folded as (20, 500, x_dim)
        mean_f, _ = model.decode(ctx, x_t.view(20, 500, 6), z.view(20, 500, -1))
    assert mean.shape == sigma.shape == (1, 10_000, 4)
    assert mean16.dtype == sigma16.dtype == torch.float32
    for t in (mean, sigma, mean16, sigma16):
        assert torch.isfinite(t).all()
    assert (sigma >= 0.1).all()
    torch.testing.assert_close(mean_f.reshape(1, 10_000, 4), mean, atol=1e-5, rtol=0)
    # bf16 has ~3 significant digits; the outputs here are O(0.1-1), measured error ~2e-3.
    assert float((mean16 - mean).abs().max()) < 0.02
    assert float((sigma16 - sigma).abs().max()) < 0.02


def test_sample_z_and_elbo():
    model = _model()
    gen = torch.Generator().manual_seed(5)
    ctx = model.encode(torch.randn(2, 6, 3, generator=gen), torch.randn(2, 6, 2, generator=gen))
    z1 = model.sample_z(ctx, 4, generator=torch.Generator().manual_seed(7))
    z2 = model.sample_z(ctx, 4, generator=torch.Generator().manual_seed(7))
    z3 = model.sample_z(ctx, 4, generator=torch.Generator().manual_seed(8))
    assert z1.shape == (2, 4, model.latent_dim)
    assert torch.equal(z1, z2) and not torch.equal(z1, z3)

    # A tiny fixed dataset: y = (sin x, cos x) with padded contexts, one row empty.
    x = torch.rand(4, 20, 3, generator=gen) * 4 - 2
    y = torch.stack([torch.sin(2 * x[..., 0]), torch.cos(x[..., 1])], -1)
    mask_c = torch.arange(20)[None, :] < torch.tensor([[8], [3], [0], [10]])
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)

    def loss_at(seed: int) -> tuple[torch.Tensor, dict[str, float]]:
        return model.elbo_loss(x, y, x, y, mask_c=mask_c, generator=torch.Generator().manual_seed(seed))

    with torch.no_grad():
        start, info = loss_at(0)
    assert set(info) == {"nll", "kl"} and info["kl"] >= 0
    for step in range(40):
        loss, _ = loss_at(step)
        opt.zero_grad()
        loss.backward()
        assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
        opt.step()
    with torch.no_grad():
        end, _ = loss_at(0)
    print(f"ELBO loss {float(start):.3f} -> {float(end):.3f}")
    assert math.isfinite(float(start)) and float(end) < float(start) - 0.3


def test_log_likelihood_shapes_and_prior_mean():
    model = _model()
    gen = torch.Generator().manual_seed(6)
    x_c, y_c = torch.randn(2, 5, 3, generator=gen), torch.randn(2, 5, 2, generator=gen)
    x_t, y_t = torch.randn(2, 7, 3, generator=gen), torch.randn(2, 7, 2, generator=gen)
    with torch.no_grad():
        ll0 = model.log_likelihood(x_c, y_c, x_t, y_t, n_z=0)
        ll4 = model.log_likelihood(x_c, y_c, x_t, y_t, n_z=4, generator=torch.Generator().manual_seed(0))
        ctx = model.encode(x_c, y_c)
        mean, sigma = model.decode(ctx, x_t, ctx.prior_mu)
    assert ll0.shape == ll4.shape == (2, 7) and torch.isfinite(ll4).all()
    torch.testing.assert_close(ll0, torch.distributions.Normal(mean, sigma).log_prob(y_t).sum(-1))


def test_heads_must_divide_dims():
    with pytest.raises(ValueError):
        ANP(1, 1, det_dim=8, heads=3)
