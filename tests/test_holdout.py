"""h's holdout split: with ``ensemble.holdout_split: fixed`` no fit holds out a row an earlier fit trained on."""

import torch

from casrl import RunSpec, run
from casrl.run import resolve_config
from casrl.checkpoint import MemoryCheckpointStore
from casrl.models.ensemble import GaussianEnsemble
from casrl.models.holdout import stable_holdout
from casrl.pretrain_cache import MemoryPretrainCache
from casrl.sinks import ListSink
from test_ensemble import _data


def test_a_rows_label_is_its_own_whatever_its_position_or_company() -> None:
    x = torch.randn(20_000, 5, generator=torch.Generator().manual_seed(0))
    held = stable_holdout(x, 0.1)
    assert 0.09 < held.float().mean().item() < 0.11
    perm = torch.randperm(x.shape[0], generator=torch.Generator().manual_seed(1))
    assert torch.equal(stable_holdout(x[perm], 0.1), held[perm])  # position does not matter
    assert torch.equal(stable_holdout(x[:777], 0.1), held[:777])  # nor the rows beside it
    assert not stable_holdout(x, 0.0).any() and stable_holdout(x, 0.5).float().mean().item() > 0.45
    # one bit of one feature moves a row to an unrelated bin: neighbours are not labelled alike
    nudged = x.clone()
    nudged[:, 0] = torch.nextafter(nudged[:, 0], torch.full_like(nudged[:, 0], float("inf")))
    agree = (stable_holdout(nudged, 0.1) == held).float().mean().item()
    assert agree < 0.85  # independent labels agree on 0.9^2 + 0.1^2 = 82 % of rows


def _refits(fixed: bool) -> tuple[list[float], float, float]:
    """Five warm-started fits on growing data: the share of each holdout an earlier fit trained on."""
    x, y = _data(1000, 3)
    x_test, y_test = _data(1000, 4)
    torch.manual_seed(0)
    model = GaussianEnsemble(3, 2, members=2, hidden=(32, 32))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    trained = torch.zeros(1000, dtype=torch.bool)
    model.in_norm.fit(x), model.out_norm.fit(y)
    mse_before = model.evaluate(x_test, y_test)[1]
    seen = []
    for n in (200, 400, 600, 800, 1000):
        rep = model.fit(x[:n], y[:n], opt, epochs=4, batch_size=64, generator=gen, fixed_split=fixed)
        hold = torch.zeros(n, dtype=torch.bool)
        hold[rep.holdout_idx] = True
        seen.append(float((hold & trained[:n]).sum()) / float(hold.sum()))
        trained[:n] |= ~hold
    return seen, mse_before, model.evaluate(x_test, y_test)[1]


def test_a_fixed_split_never_holds_out_what_an_earlier_fit_trained_on_and_h_still_learns() -> None:
    redrawn, _, _ = _refits(fixed=False)
    fixed, mse_before, mse_after = _refits(fixed=True)
    # the recorded behaviour: the later holdouts are mostly rows already trained on
    assert redrawn[0] == 0.0 and min(redrawn[2:]) > 0.5, redrawn
    assert fixed == [0.0] * 5, fixed
    assert mse_after < 0.2 * mse_before, (mse_before, mse_after)


def test_the_default_leaves_every_recorded_key_alone_and_fixed_is_its_own_pretraining() -> None:
    spec = RunSpec(env="cartpole", method="pets", seed=1, preset="smoke",
                   overrides={"env.episode_steps": 10, "eval.grid_size": {"l": 2, "p_m": 1, "c_m": 1}, "adapt_episodes": 1})
    assert "holdout_split" not in resolve_config(spec).ensemble.model_dump()
    cache = MemoryPretrainCache()
    keys, holdout_nll = [], []
    for extra in ({}, {"ensemble.holdout_split": "fixed"}):
        sink = ListSink()
        out = run(RunSpec(**{**spec.model_dump(), "overrides": {**spec.overrides, **extra}}), sink,
                  MemoryCheckpointStore(), pretrain_cache=cache)
        assert out["pretrain_cache_hit"] is False
        keys.append(out["pretrain_cache_key"])
        holdout_nll.append([r["metrics"]["h_holdout_nll"] for r in sink.records if "h_holdout_nll" in r["metrics"]])
    assert keys[0] != keys[1]
    # the run's fits score another holdout under `fixed`: the option reaches h's fit through run()
    assert holdout_nll[0] and len(holdout_nll[0]) == len(holdout_nll[1]) and holdout_nll[0] != holdout_nll[1]
