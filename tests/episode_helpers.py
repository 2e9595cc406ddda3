"""Random-action episodes on a real environment: cheap, seeded data for the model tests."""

import numpy as np
import torch

from casrl.buffer import Episode


def random_episode(env, params: dict[str, float], seed: int, rng: np.random.Generator, steps: int) -> Episode:
    """``steps`` transitions under uniform random actions at the disturbance ``params``."""
    obs, _ = env.reset(seed=seed, options={"params": params})
    o, a, n = [], [], []
    for _ in range(steps):
        act = rng.uniform(-1, 1, size=env.action_space.shape).astype(np.float32)
        nxt, *_ = env.step(act)
        o.append(obs), a.append(act), n.append(nxt)
        obs = nxt
    t = lambda x: torch.as_tensor(np.stack(x), dtype=torch.float32)  # noqa: E731
    return Episode(t(o), t(a), t(n), torch.zeros(steps, dtype=torch.bool))
