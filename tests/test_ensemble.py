import math

import torch

from casrl.models.ensemble import GaussianEnsemble
from casrl.models.normalizer import Normalizer


def _data(n: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 3, generator=g) * 4 - 2
    y = torch.stack([torch.sin(2 * x[:, 0]) * x[:, 1], x[:, 2] ** 2 - x[:, 0]], -1)
    noise = torch.tensor([0.05, 0.2])
    return x, y + noise * torch.randn(n, 2, generator=g)


def test_ensemble_learns_heteroscedastic_regression_and_beats_its_untrained_self():
    torch.manual_seed(0)
    model = GaussianEnsemble(3, 2, members=3, hidden=(64, 64))
    x, y = _data(3000, 0)
    x_test, y_test = _data(1000, 1)
    model.in_norm.fit(x), model.out_norm.fit(y)
    nll_before, mse_before = model.evaluate(x_test, y_test)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    model.fit(x, y, opt, epochs=40, batch_size=128, generator=torch.Generator().manual_seed(0))
    nll_after, mse_after = model.evaluate(x_test, y_test)
    # measured: NLL 1.5 -> -0.41 (standardised units), MSE 1.8 -> 0.065
    assert nll_before > 1.0
    assert nll_after < -0.25
    assert mse_after < 0.1 * mse_before
    # calibrated: each member's predicted variance matches its held-out squared error
    with torch.no_grad():
        mean, var = model.predict(x_test)
        ratio = var.mean((0, 1)) / ((mean - y_test) ** 2).mean((0, 1))
    assert torch.all((ratio > 0.5) & (ratio < 2.0)), ratio


def test_more_data_gives_better_held_out_likelihood():
    x_test, y_test = _data(1000, 5)
    results = []
    for n in (100, 2000):
        torch.manual_seed(0)
        model = GaussianEnsemble(3, 2, members=3, hidden=(64, 64))
        x, y = _data(n, 2)
        opt = torch.optim.Adam(model.parameters(), lr=3e-3)
        model.fit(x, y, opt, epochs=10, batch_size=64, generator=torch.Generator().manual_seed(0), max_grad_steps=600)
        results.append(model.evaluate(x_test, y_test)[0])
    assert results[1] < results[0] - 0.3, results


def test_members_disagree_away_from_data():
    torch.manual_seed(0)
    model = GaussianEnsemble(1, 1, members=5, hidden=(32, 32))
    x = torch.rand(500, 1) - 0.5
    y = x.clone()
    model.fit(x, y, torch.optim.Adam(model.parameters(), lr=3e-3), epochs=20, generator=torch.Generator().manual_seed(0))
    mean_in, _ = model.predict(torch.zeros(1, 1))
    mean_out, _ = model.predict(torch.full((1, 1), 6.0))
    assert mean_out.std(0).item() > 5 * mean_in.std(0).item()
    assert math.isfinite(mean_out.std(0).item())


def _static_third_input(n: int, seed: int, offset: float):
    """Two informative inputs and a third that training never sees move (std 1e-4), like the
    patient's head in feeding's T_pre; ``offset`` moves it at test time.  The target ignores it."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 3, generator=g) * 4 - 2
    x[:, 2] = offset + 1e-4 * torch.randn(n, generator=g)
    y = torch.stack([torch.sin(2 * x[:, 0]) * x[:, 1], x[:, 1] ** 2 - x[:, 0]], -1)
    return x, y + torch.tensor([0.05, 0.2]) * torch.randn(n, 2, generator=g)


def test_an_input_std_floor_keeps_a_dimension_static_in_training_from_blowing_up_later():
    """Standardised by its own std (1e-4), a 0.05 move of the static input is 500 sigmas and the
    network extrapolates far; floored at 0.05 it is 1 sigma.  The floor leaves the informative
    inputs' scaling (std about 1.15) alone."""
    x, y = _static_third_input(2000, 0, 0.0)
    errors, stds = {}, {}
    for floor in (None, 0.05):
        torch.manual_seed(0)
        model = GaussianEnsemble(3, 2, members=3, hidden=(64, 64), input_std_floor=floor)
        model.fit(x, y, torch.optim.Adam(model.parameters(), lr=3e-3), epochs=20, batch_size=128,
                  generator=torch.Generator().manual_seed(0))
        errors[floor] = [model.evaluate(*_static_third_input(1000, 10, offset))[1] for offset in (0.0, 0.05)]
        stds[floor] = model.in_norm.std.clone()
    assert torch.equal(stds[None][:2], stds[0.05][:2]) and stds[None][2] < 1e-3 and stds[0.05][2] == 0.05
    # measured (seeds 0 and 1): held-out MSE 0.27 in range; moved by 0.05, 3.4e4-4.9e4 without a floor, 0.6-1.0 with
    (base, moved), (base_f, moved_f) = errors[None], errors[0.05]
    assert abs(base_f - base) < 0.1 * base
    assert moved > 1000 * base
    assert moved_f < 5 * base_f
    # a floor is the least scale, for a constant dimension too (without one, a constant dimension is scaled by 1)
    norm = Normalizer(3, std_floor=0.05)
    norm.fit(torch.stack([torch.zeros(50), 1e-5 * torch.randn(50), torch.randn(50)], -1))
    assert torch.equal(norm.std[:2], torch.full((2,), 0.05)) and norm.std[2] > 0.5
