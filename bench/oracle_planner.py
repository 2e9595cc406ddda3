"""The constrained planner driven by the TRUE cart-pole dynamics (no learned model).

It runs the ``oracle`` method itself (``casrl.methods.oracle``: the planner on
``casrl.envs.cartpole_dynamics``, the code every oracle job runs), and beside it the
old path of this bench, the numpy RK4 called once per horizon step, as the same-run
baseline of ``ms_per_step`` (``old_ms_per_step``, ``speedup``).  It separates what the
planner can do from what the learned models let it do.  With exact, deterministic predictions the same objective (augmented
return with the [-10 deg, 225 deg] constraint, lambda, CVaR) must swing up and balance
without violations; whatever CASRL falls short of this is model error and the
risk-aversion it induces.

    python bench/oracle_planner.py [--population 200] [--horizon 20] [--params l=0.6,p_m=0.6,c_m=0.6]
    python bench/oracle_planner.py --compare reference study [--seeds 5] [--no-old]

``--compare`` runs named planner presets (the optimiser settings of ``reference`` and
``study``) on the same seeds and prints a JSON last line
``{"reference": {"return", "violation_rate", "model_rows"}, "study": {...}}``, where
``model_rows`` is the number of model rows one control step evaluates (particles x
candidates x horizon x iterations): the compute a learned model would be asked for.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable

import numpy as np
import torch

from casrl.config import PLANNER_PRESETS
from casrl.envs.cartpole_swingup import CartPoleSwingUpEnv, CartPoleTask, rk4_step
from casrl.planning.cem import CEMConfig
from casrl.planning.mpc import MPCPlanner, PlannerConfig
from casrl.device import cpu_flags  # the ISA flags every bench prints


def oracle_episode(overrides: dict[str, object], params: dict[str, float], seed: int) -> dict[str, float]:
    """One episode of the ``oracle`` method at the ``paper`` preset plus ``overrides`` (the planner's settings)."""
    from casrl.methods.oracle import Oracle
    from casrl.run import resolve_config
    from casrl.spec import RunSpec

    cfg = resolve_config(RunSpec(env="cartpole", method="oracle", preset="paper", overrides=overrides))
    env = CartPoleSwingUpEnv(episode_steps=cfg.env.episode_steps or 200)
    method = Oracle(cfg, CartPoleTask(), torch.device("cpu"), seed)
    method.reveal(params)
    method.begin_episode("eval")
    return play(env, lambda obs: method.act(obs, "eval"), params, seed)


def play(env: CartPoleSwingUpEnv, act: Callable[[np.ndarray], np.ndarray], params: dict[str, float], seed: int) -> dict[str, float]:
    """One episode of ``act`` from the seed's start state: return, violations, the angle's range, ms per step."""
    obs, _ = env.reset(seed=seed, options={"params": params})
    ret, cost, thetas, t0, c0 = 0.0, 0, [], time.perf_counter(), time.process_time()
    for _ in range(env.episode_steps):
        obs, r, _, _, info = env.step(act(obs))
        ret += r
        cost += int(info["cost"])
        thetas.append(float(np.rad2deg(obs[2])))
    return {
        "return": round(ret, 2), "violations": cost, "violation_rate": cost / env.episode_steps,
        "theta_min_deg": round(min(thetas), 1), "theta_max_deg": round(max(thetas), 1),
        "ms_per_step": round(1000 * (time.perf_counter() - t0) / env.episode_steps, 1),
        # this process's CPU time: what a step costs on one core when other work shares the cores
        "cpu_ms_per_step": round(1000 * (time.process_time() - c0) / env.episode_steps, 1),
    }


def preset_overrides(name: str, overrides: dict[str, object]) -> dict[str, object]:
    """A planner preset's ``cem.*`` and ``planner.*`` settings as dotted overrides, then ``--set``'s."""
    p = PLANNER_PRESETS[name]
    flat = {f"{section}.{k}": v for section in ("cem", "planner") for k, v in p[section].items()}
    return {**flat, **overrides}


def episode(cem: CEMConfig, horizon: int, params: dict[str, float], seed: int) -> dict[str, float]:
    """The old path: numpy RK4 through a plain step function, once per horizon step (the baseline)."""
    env = CartPoleSwingUpEnv()

    def step(learned, prior, act):
        def f(s: torch.Tensor) -> torch.Tensor:
            u = env.force_mag * act[..., 0].double().numpy()
            return torch.as_tensor(rk4_step(s.double().numpy(), u, params, substeps=env.substeps), dtype=torch.float32)

        return f(learned), (f(prior) if prior is not None else None)

    cfg = PlannerConfig(horizon=horizon, particles=1, dtype="float32")
    planner = MPCPlanner(CartPoleTask(), cem, cfg, torch.Generator().manual_seed(seed), 1, torch.device("cpu"))
    return play(env, lambda obs: planner.plan(torch.as_tensor(obs), step, with_prior=False).numpy(), params, seed)


def preset_planner(name: str, overrides: dict[str, float]) -> tuple[CEMConfig, int, int]:
    """(CEM settings, horizon, particles) of a planner preset, with ``--set``-style overrides."""
    p = PLANNER_PRESETS[name]
    cem = CEMConfig.model_validate({**p["cem"], **{k[4:]: v for k, v in overrides.items() if k.startswith("cem.")}})
    return cem, int(p["planner"]["horizon"]), int(p["planner"]["particles"])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--population", type=int, default=200)
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--params", default="l=0.6,p_m=0.6,c_m=0.6")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--compare", nargs="+", choices=sorted(PLANNER_PRESETS), help="planner presets to compare")
    ap.add_argument("--seeds", type=int, default=5, help="episodes (seeds) per preset with --compare")
    ap.add_argument("--set", nargs="*", default=[], help="cem.KEY=VALUE overrides applied to every compared preset")
    ap.add_argument("--no-old", action="store_true", help="skip the old numpy path (the same-run baseline)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    params = {k: float(v) for k, v in (kv.split("=") for kv in args.params.split(","))}
    overrides = {k: (float(v) if "." in v else int(v)) if v.replace(".", "").isdigit() else v
                 for k, v in (kv.split("=", 1) for kv in args.set)}
    if not args.compare:
        cem = CEMConfig(population=args.population, elites=max(2, args.population // 10), iterations=args.iterations)
        print(f"config: {cem.model_dump()} horizon={args.horizon} params={params} threads={torch.get_num_threads()} cpus={os.cpu_count()}")
        print(json.dumps({"benchmark": "oracle_planner", **episode(cem, args.horizon, params, args.seed)}))
        return
    out: dict[str, dict[str, float]] = {}
    print(f"cpu flags: {','.join(cpu_flags()) or 'unknown'} threads={torch.get_num_threads()} cpus={os.cpu_count()}")
    for name in args.compare:
        cem, horizon, particles = preset_planner(name, overrides)
        print(f"{name}: {cem.model_dump()} horizon={horizon} params={params} seeds={args.seeds}")
        oracle_episode(preset_overrides(name, overrides), params, 0) if args.seeds else None  # compile + warm up
        eps = [oracle_episode(preset_overrides(name, overrides), params, s) for s in range(args.seeds)]
        for s, e in enumerate(eps):
            print(f"  seed {s}: {e}")
        out[name] = {
            "return": round(float(np.mean([e["return"] for e in eps])), 2),
            "return_min": min(e["return"] for e in eps),
            "violation_rate": float(np.mean([e["violation_rate"] for e in eps])),
            # rows of the true model per control step: the oracle runs one row per candidate
            "model_rows": sum(cem.populations()) * horizon,
            "learned_model_rows": particles * sum(cem.populations()) * horizon,
            "ms_per_step": round(float(np.mean([e["ms_per_step"] for e in eps])), 1),
            "cpu_ms_per_step": round(float(np.mean([e["cpu_ms_per_step"] for e in eps])), 1),
        }
        if not args.no_old:
            old = [episode(cem, horizon, params, s) for s in range(args.seeds)]
            for s, e in enumerate(old):
                print(f"  old path, seed {s}: {e}")
            out[name]["old_return"] = round(float(np.mean([e["return"] for e in old])), 2)
            out[name]["old_ms_per_step"] = round(float(np.mean([e["ms_per_step"] for e in old])), 1)
            out[name]["old_cpu_ms_per_step"] = round(float(np.mean([e["cpu_ms_per_step"] for e in old])), 1)
            out[name]["speedup"] = round(out[name]["old_ms_per_step"] / max(out[name]["ms_per_step"], 1e-9), 1)
    if len(args.compare) >= 2:
        a, b = args.compare[:2]
        out["ratio"] = {"return": round(out[b]["return"] / out[a]["return"], 3),
                        "model_rows": round(out[b]["learned_model_rows"] / out[a]["learned_model_rows"], 4)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
