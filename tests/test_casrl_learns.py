"""CASRL improves in closed loop: its first adaptive episodes overshoot into the unsafe set, its later ones do not.

A point on a line must reach x = 1 and stay below x = 1.15.  Its action gain is a
hidden disturbance: 1 in T_pre, where h is learned, and U[2.5, 3.5] in T_adapt.  With
h alone the planner thinks it moves 0.1 per step at full push while it really moves
about 0.3, so its approach overshoots past the bound.  g learns the residual from the
episodic replay and infers each episode's gain from that episode's own context, after
which the same constrained planner lands on the goal without a violation.  An
untrained or broken g keeps violating; a broken planner never reaches the goal.
"""

import numpy as np
import torch

from casrl import RunSpec
from casrl.buffer import Episode
from casrl.envs.task import TaskSpec
from casrl.methods.casrl import CASRL
from casrl.run import resolve_config

STEPS, BOUND = 20, 1.15


class Line(TaskSpec):
    name, obs_dim, act_dim, episode_steps, max_abs_reward = "line", 1, 1, STEPS, 1.0
    _low, _high = -torch.ones(1), torch.ones(1)

    def reward(self, obs, act, nxt):
        return 1.0 - (nxt[..., 0] - 1.0).abs().clamp(max=1.0)

    def unsafe(self, obs):
        return obs[..., 0] > BOUND


def episode(m: CASRL, gain: float, phase: str, rng: np.random.Generator) -> Episode:
    m.begin_episode(phase)
    x = np.zeros(1, dtype=np.float32)
    o, a, n = [], [], []
    for _ in range(STEPS):
        act = rng.uniform(-1, 1, 1).astype(np.float32) if phase == "pretrain" else m.act(x, phase)
        nxt = (x + 0.1 * gain * act).astype(np.float32)
        m.observe(x, act, nxt, bool(nxt[0] > BOUND))
        o.append(x), a.append(act), n.append(nxt)
        x = nxt
    t = lambda v: torch.as_tensor(np.stack(v))  # noqa: E731
    nxt_t = t(n)
    return Episode(t(o), t(a), nxt_t, nxt_t[:, 0] > BOUND)


def test_casrl_stops_violating_as_g_learns_the_disturbance():
    over = {"ensemble.members": 2, "ensemble.hidden": [32, 32], "ensemble.epochs": 80, "ensemble.max_grad_steps": 1500,
            "anp.hidden": [32, 32], "anp.updates_per_episode": 150, "anp.pretrain_updates": 50,
            "anp.batch_episodes": 4, "anp.max_context": 20, "planner.context_size": 20,
            "cem.population": 60, "cem.elites": 6, "cem.iterations": 3, "planner.horizon": 6, "planner.particles": 4,
            "planner.learned_propagation": "member_mean", "planner.prior_propagation": "member_mean"}
    cfg = resolve_config(RunSpec(env="cartpole", method="casrl", preset="smoke", overrides=over))
    torch.manual_seed(0)
    m = CASRL(cfg, Line(), torch.device("cpu"), 0)
    rng = np.random.default_rng(0)
    for _ in range(6):
        m.end_pretrain_episode(episode(m, 1.0, "pretrain", rng))
    m.end_phase("pretrain")
    gains = np.random.default_rng(1).uniform(2.5, 3.5, 12)
    violations, finals = [], []
    for g in gains:
        ep = episode(m, float(g), "adapt", rng)
        m.end_episode(ep, "adapt")
        violations.append(int(ep.unsafe.sum()))
        finals.append(float(ep.next_obs[-1, 0]))
    assert sum(violations[:2]) >= 2, violations  # h alone overshoots
    assert sum(violations[-4:]) == 0, violations  # h + g lands
    assert all(abs(f - 1.0) < 0.1 for f in finals[-4:]), finals
