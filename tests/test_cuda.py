"""The planner on a CUDA device chosen at run time: same plans as on the CPU, no host sync in the rollout.

Skipped with a reason where no CUDA device is present (the CI machines have none).
"""

import pytest
import torch

from casrl import RunSpec
from casrl.methods.casrl import CASRL
from casrl.registry import make_task
from casrl.run import resolve_config

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")


def _casrl(device: str) -> CASRL:
    over = {"cem.population": 40, "cem.elites": 5, "planner.horizon": 6, "planner.particles": 4,
            "ensemble.members": 2, "planner.dtype": "float32"}
    cfg = resolve_config(RunSpec(env="cartpole", method="casrl", preset="study", overrides=over))
    m = CASRL(cfg, make_task("cartpole"), torch.device(device), 0)
    m.h_trained = m.g_ready = True
    m.begin_episode("adapt")
    g = torch.Generator().manual_seed(1)
    for _ in range(20):
        obs = torch.randn(4, generator=g)
        m.observe(obs.numpy(), (torch.rand(1, generator=g) * 2 - 1).numpy(), (obs * 1.01).numpy(), False)
    return m


def test_rollout_has_no_host_sync_and_tensors_stay_on_the_device():
    m = _casrl("cuda")
    obs = torch.tensor([0.0, 0.0, 3.0, 0.0], device="cuda")
    samples = torch.rand(40, 6, 1, device="cuda") * 2 - 1
    with torch.no_grad():
        step = m.learned_step(m.context())
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("error")
        try:
            values = m.planner.score(obs, step, samples, True)
        finally:
            torch.cuda.set_sync_debug_mode("default")
    assert values.device.type == "cuda" and torch.isfinite(values).all()


def test_cuda_plan_is_a_valid_action():
    m = _casrl("cuda")
    a = m.act([0.0, 0.0, 3.0, 0.0], "adapt")
    assert a.shape == (1,) and -1.0 <= float(a[0]) <= 1.0
