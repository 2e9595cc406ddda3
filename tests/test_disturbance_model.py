"""g earns its place: under a disturbance, h + g predicts better than h alone.

h is learned at the nominal parameters (T_pre); the test episodes use a short, light
pole from the corner of T_adapt.  g is trained on other episodes at random T_adapt
parameters and predicts each held-out transition from a causal context of the same
episode (what the planner sees), so it must infer the disturbance, not memorise it.
Random actions keep the test cheap; the fixed seeds make it repeatable.
"""

import numpy as np
import torch

from casrl import RunSpec
from casrl.methods.casrl import CASRL
from casrl.registry import disturbance_space, make_env, make_task
from casrl.run import resolve_config
from episode_helpers import random_episode

STEPS = 60


def _episode(env, params, seed, rng):
    return random_episode(env, params, seed, rng, STEPS)


def test_h_plus_g_beats_h_alone_under_a_disturbance():
    over = {"env.episode_steps": STEPS, "ensemble.hidden": [64, 64], "ensemble.epochs": 60, "ensemble.max_grad_steps": 1500,
            "anp.hidden": [64, 64], "anp.updates_per_episode": 40, "anp.pretrain_updates": 50, "anp.batch_episodes": 4,
            "anp.max_context": 60, "planner.context_size": 60}
    cfg = resolve_config(RunSpec(env="cartpole", method="casrl", preset="smoke", overrides=over))
    torch.manual_seed(0)
    m = CASRL(cfg, make_task("cartpole", STEPS), torch.device("cpu"), 0)
    env = make_env("cartpole", STEPS)
    rng = np.random.default_rng(0)
    space = disturbance_space("cartpole")
    for i in range(12):  # T_pre: h learns the nominal dynamics
        m.end_pretrain_episode(_episode(env, space.nominal(), i, rng))
    m.end_phase("pretrain")
    for i in range(25):  # T_adapt: g learns the residual, conditioned on each episode's own context
        m.end_episode(_episode(env, space.sample(np.random.default_rng(100 + i)), 100 + i, rng), "adapt")
    corner = {"l": 0.25, "p_m": 0.3, "c_m": 0.9}
    h_err, hg_err = [], []
    for i in range(4):
        ep = _episode(env, corner, 500 + i, rng)
        h_err.append(m.h_prediction_errors(ep)[0])
        hg_err.append(m.prediction_errors(ep)[0])
    h_mse, hg_mse = float(np.mean(h_err)), float(np.mean(hg_err))
    assert hg_mse <= 0.7 * h_mse, (hg_mse, h_mse)
