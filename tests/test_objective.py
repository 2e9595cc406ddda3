import math

import pytest
import torch

from casrl.planning.objective import augmented_return, cvar, default_lambda


def test_cvar_is_mean_of_worst_tail():
    values = torch.tensor([[5.0, 1.0, 3.0, 2.0, 4.0, 10.0, 7.0, 6.0, 9.0, 8.0]])
    assert cvar(values, 0.1).item() == pytest.approx(1.0)
    assert cvar(values, 0.2).item() == pytest.approx(1.5)
    assert cvar(values, 0.5).item() == pytest.approx(3.0)
    assert cvar(values, 1.0).item() == pytest.approx(5.5)  # risk-neutral


def test_cvar_prefers_the_safer_of_equal_means():
    risky = torch.tensor([0.0, 0.0, 10.0, 10.0])
    steady = torch.tensor([5.0, 5.0, 5.0, 5.0])
    both = torch.stack([risky, steady])
    assert cvar(both, 1.0)[0] == cvar(both, 1.0)[1]
    assert torch.argmax(cvar(both, 0.25)).item() == 1


def test_cvar_rejects_bad_alpha():
    with pytest.raises(ValueError):
        cvar(torch.zeros(1, 3), 0.0)


def test_augmented_return_indicators():
    pop, P, H = 2, 4, 3
    rewards = torch.ones(pop, P, H)
    unsafe = torch.zeros(pop, P, H, dtype=torch.bool)
    unsafe[1, 0, 2] = True  # one particle of candidate 1 unsafe at the last step: Pr = 0.25
    prior = torch.zeros(pop, P, H, dtype=torch.bool)
    prior[0, :, 0] = True  # candidate 0's prior rollout unsafe at step 0
    oob = torch.zeros(pop, H, dtype=torch.bool)
    oob[1, 1] = True
    lam = 100.0
    out = augmented_return(rewards, lam, 0.0, unsafe, prior, oob)
    assert out.shape == (pop, P)
    assert torch.allclose(out[0], torch.full((P,), 3.0 - lam))  # prior term only
    assert torch.allclose(out[1], torch.full((P,), 3.0 - 2 * lam))  # learned + action terms
    # delta above the unsafe fraction switches the learned term off
    out = augmented_return(rewards, lam, 0.3, unsafe, None, None)
    assert torch.allclose(out[1], torch.full((P,), 3.0))


def test_lambda_dominates_any_reward():
    lam = default_lambda(1.0, 20)
    assert lam >= 1.0 * 20
    assert math.isfinite(lam)
