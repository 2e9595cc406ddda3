"""CVaR inside the closed loop: risk aversion over particles changes what the planner does.

A point moves right by ``0.1 a`` per step.  Pushing hard (``a > 0.5``) is faster, but in
the model 3 of 20 particles (15 %) then fall into the unsafe set, at a small reward
cost.  The true system behaves like the model: a hard push falls with probability 0.15.
With delta = 0.2 the chance constraint tolerates a 15 % risk, so only the risk measure
decides: the mean (alpha = 1) takes the fast, risky push; CVaR_0.2 looks at the worst
4 particles, 3 of which fall, and keeps to the safe speed.
"""

import torch

from casrl.envs.task import TaskSpec
from casrl.planning.cem import CEMConfig
from casrl.planning.mpc import MPCPlanner, PlannerConfig

UNLUCKY, PARTICLES, PENALTY = 3, 20, 0.15


class RiskyPush(TaskSpec):
    name, obs_dim, act_dim, episode_steps, max_abs_reward = "risky-push", 2, 1, 40, 1.0
    _low, _high = -torch.ones(1), torch.ones(1)

    def reward(self, obs, act, nxt):
        return (nxt[..., 0] - obs[..., 0]) - PENALTY * (nxt[..., 1] - obs[..., 1])

    def unsafe(self, obs):
        return obs[..., 1] > 0.5


def model_step(learned, prior, act):
    """Particle j of every candidate is 'unlucky' when j < UNLUCKY (rows are candidate-major)."""
    j = torch.arange(learned.shape[1]) % PARTICLES
    fall = (act[..., 0] > 0.5) & (j < UNLUCKY)[None]
    nxt = torch.stack([learned[..., 0] + 0.1 * act[..., 0], learned[..., 1] + fall.float()], -1)
    return nxt, None


def closed_loop(alpha: float, seed: int) -> tuple[int, float]:
    cfg = PlannerConfig(horizon=5, particles=PARTICLES, cvar_alpha=alpha, delta=0.2, action_cost=0.0,
                        dtype="float32", prior_constraint=False)
    planner = MPCPlanner(RiskyPush(), CEMConfig(population=60, elites=6, iterations=3), cfg,
                         torch.Generator().manual_seed(seed), members=1, device=torch.device("cpu"))
    true = torch.Generator().manual_seed(1000 + seed)
    s, falls, pushes = torch.zeros(2), 0, []
    for _ in range(40):
        a = planner.plan(s, model_step, with_prior=False)
        fell = bool(a[0] > 0.5) and bool(torch.rand(1, generator=true) < 0.15)
        falls += int(fell)
        pushes.append(float(a[0]))
        s = torch.tensor([float(s[0]) + 0.1 * float(a[0]), 0.0])  # a fall is counted, then the point is reset upright
    return falls, sum(pushes) / len(pushes)


def test_cvar_avoids_the_risky_push_that_the_mean_takes():
    for seed in (0, 1):
        falls_cvar, push_cvar = closed_loop(0.2, seed)
        falls_mean, push_mean = closed_loop(1.0, seed)
        assert falls_cvar == 0 and push_cvar <= 0.5
        assert falls_mean >= 2 and push_mean > 0.7
