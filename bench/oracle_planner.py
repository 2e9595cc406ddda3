"""The constrained CEM planner driven by the TRUE cart-pole dynamics (no learned model).

A diagnostic, not a method: it separates what the planner can do from what the learned
models let it do.  With exact, deterministic predictions the same objective (augmented
return with the [-10 deg, 225 deg] constraint, lambda, CVaR) must swing up and balance
without violations; whatever CASRL falls short of this is model error and the
risk-aversion it induces (delta = 0 over stochastic particles).

    python bench/oracle_planner.py [--population 200] [--horizon 20] [--params l=0.6,p_m=0.6,c_m=0.6]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

from casrl.envs.cartpole_swingup import CartPoleSwingUpEnv, CartPoleTask, rk4_step
from casrl.planning.cem import CEMConfig
from casrl.planning.mpc import MPCPlanner, PlannerConfig


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--population", type=int, default=200)
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--params", default="l=0.6,p_m=0.6,c_m=0.6")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    params = {k: float(v) for k, v in (kv.split("=") for kv in args.params.split(","))}
    env = CartPoleSwingUpEnv()

    def step(learned, prior, act):
        def f(s: torch.Tensor) -> torch.Tensor:
            u = env.force_mag * act[..., 0].double().numpy()
            return torch.as_tensor(rk4_step(s.double().numpy(), u, params, substeps=env.substeps), dtype=torch.float32)

        return f(learned), (f(prior) if prior is not None else None)

    cfg = PlannerConfig(horizon=args.horizon, particles=1, dtype="float32")
    cem = CEMConfig(population=args.population, elites=max(2, args.population // 10), iterations=args.iterations)
    planner = MPCPlanner(CartPoleTask(), cem, cfg, torch.Generator().manual_seed(args.seed), 1, torch.device("cpu"))
    print(f"config: {cem.model_dump()} {cfg.model_dump()} params={params} threads={torch.get_num_threads()} cpus={os.cpu_count()}")
    obs, _ = env.reset(seed=args.seed, options={"params": params})
    ret, cost, thetas, t0 = 0.0, 0, [], time.perf_counter()
    for _ in range(env.episode_steps):
        a = planner.plan(torch.as_tensor(obs), step, with_prior=False).numpy()
        obs, r, _, _, info = env.step(a)
        ret += r
        cost += int(info["cost"])
        thetas.append(float(np.rad2deg(obs[2])))
    print(json.dumps({
        "benchmark": "oracle_planner", "return": round(ret, 2), "violations": cost,
        "theta_min_deg": round(min(thetas), 1), "theta_max_deg": round(max(thetas), 1),
        "ms_per_step": round(1000 * (time.perf_counter() - t0) / env.episode_steps, 1),
    }))


if __name__ == "__main__":
    main()
