"""anp.residual_targets (H11): g's extra targets drawn where h is wrong, the context left uniform.

The audits found g correcting nothing near upright at the long pole, where h's residual is
largest and the transitions are few. The option leans g's likelihood on such transitions.
These tests show that it does so (the batches hold more of them) and that g, trained on the
same data for the same number of updates, then fits a rare region of large residual better.
Whether that plans better is the probe's question, not a test's.
"""

from __future__ import annotations

import torch

from casrl import RunSpec
from casrl.buffer import Episode
from casrl.methods.casrl import CASRL
from casrl.registry import make_task
from casrl.run import resolve_config


def _casrl(residual_targets: bool) -> CASRL:
    overrides = {"anp.residual_targets": residual_targets, "anp.hidden": [64, 64], "anp.batch_episodes": 4,
                 "anp.max_context": 60, "anp.extra_targets": 20}
    spec = RunSpec(env="cartpole", method="casrl", seed=3, preset="smoke", overrides=overrides)
    return CASRL(resolve_config(spec), make_task("cartpole"), torch.device("cpu"), 3)


def _episodes(m: CASRL, n: int, steps: int, seed: int) -> list[Episode]:
    """g's inputs and targets: h right (residual 0) except where the first input is above 1.5 (about 7 %),
    where h's residual is a smooth bump of size 2 in every output (h wrong in a rare region)."""
    gen = torch.Generator().manual_seed(seed)
    out = []
    d = m.task.obs_dim
    for _ in range(n):
        x = torch.randn(steps, m.in_dim, generator=gen)
        hot = (x[:, 0] > 1.5).float()[:, None]
        y = hot * (2.0 + torch.sin(x[:, 1:2])) + 0.05 * torch.randn(steps, d, generator=gen)
        ep = Episode(torch.zeros(steps, d), torch.zeros(steps, 1), torch.zeros(steps, d), torch.zeros(steps, dtype=torch.bool))
        ep.extras["x"], ep.extras["y"] = x, y
        out.append(ep)
    return out


def _hot_error(m: CASRL, episodes: list[Episode]) -> tuple[float, float]:
    """g's mean-prediction MSE on held-out episodes' hot and cold transitions, each from a context of 40 of the episode's."""
    hot_err, cold_err = [], []
    with torch.no_grad():
        for ep in episodes:
            x, y = ep.extras["x"], ep.extras["y"]
            ctx = m.g.encode(x[None, :40], y[None, :40])
            mean, _ = m.g.decode(ctx, x[None, 40:], ctx.prior_mu[:, None, :])
            err = (mean[0] - y[40:]).pow(2).mean(-1)
            hot = x[40:, 0] > 1.5
            hot_err.append(err[hot]), cold_err.append(err[~hot])
    return float(torch.cat(hot_err).mean()), float(torch.cat(cold_err).mean())


def test_the_batches_lean_on_large_residuals_and_the_contexts_do_not():
    shares = {}
    for flag in (False, True):
        m = _casrl(flag)
        episodes = _episodes(m, 6, 150, seed=0)
        tgt_big, tgt_all, ctx_big, ctx_all = 0, 0, 0, 0
        for _ in range(200):
            targets, rows = m.g_batch(episodes)
            for (x, y), r in zip(targets, rows):
                big = x[:, 0] > 1.5
                tgt_big += int(big.sum()); tgt_all += big.numel()
                ctx_big += int(big[r].sum()); ctx_all += r.numel()
        shares[flag] = (tgt_big / tgt_all, ctx_big / ctx_all)
    (t_off, c_off), (t_on, c_on) = shares[False], shares[True]
    assert t_on > 1.5 * t_off  # the targets hold many more of the rare transitions
    assert abs(c_on - c_off) < 0.02  # the contexts the same share: uniform in both


def test_g_fits_a_rare_region_of_large_residual_better_at_the_same_budget():
    errors = {}
    for flag in (False, True):
        m = _casrl(flag)
        m.train_g(_episodes(m, 12, 150, seed=1), 300)
        errors[flag] = _hot_error(m, _episodes(m, 6, 150, seed=2))
    (hot_off, cold_off), (hot_on, cold_on) = errors[False], errors[True]
    assert hot_on < 0.8 * hot_off, errors  # the cold region's error may rise: the trade the probe weighs
