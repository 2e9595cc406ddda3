"""Where the cart-pole task can be done: the oracle's return over an evaluation grid, and a balance check.

    python bench/ceiling_map.py --grid 3 [--planner study|strong] [--true-reward] [--seeds 1] [--out FILE.csv]
    python bench/ceiling_map.py --balance

``--grid N`` runs the ``oracle`` method (the planner on the true dynamics) once per cell of
the N^3 grid over T_adapt, with the episode seed of that cell in a seed-0 run, and prints
one row per cell and a JSON last line (mean over cells, the feasible count at >= 100).
``--planner strong`` is CEM 400 x 5 iterations at horizon 30 (about 6x the study
planner's model rows); ``--true-reward`` plans with the episode's true pole length in the
reward (every method plans with the nominal 0.6).

``--balance`` asks whether a pole can be *held* upright at all: a discrete LQR on the
linearised true dynamics at the 20 Hz control rate, saturated at the force limit, started
upright with a 3 degree tilt, for the 8 corners and the centre.  A pole that can be held
but is not reached is a swing-up (planning) limit, not a control-authority one.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time

import numpy as np
import torch

from casrl.envs.cartpole_swingup import CONTROL_DT, CartPoleSwingUpEnv, CartPoleTask, rk4_step, state_unsafe
from casrl.envs.disturbance import CARTPOLE_SPACE
from casrl.methods.oracle import Oracle
from casrl.run import _seed, resolve_config
from casrl.spec import RunSpec

PLANNERS: dict[str, dict[str, object]] = {
    "study": {},
    "strong": {"cem.kind": "cem", "cem.population": 400, "cem.elites": 40, "cem.iterations": 5, "planner.horizon": 30},
}


def oracle_return(params: dict[str, float], env_seed: int, overrides: dict[str, object]) -> dict[str, float]:
    cfg = resolve_config(RunSpec(env="cartpole", method="oracle", preset="study", overrides=overrides))
    env = CartPoleSwingUpEnv()
    method = Oracle(cfg, CartPoleTask(), torch.device("cpu"), 0)
    obs, _ = env.reset(seed=env_seed, options={"params": params})
    method.reveal(params)
    method.begin_episode("eval")
    ret, cost, top = 0.0, 0, 180.0
    for _ in range(env.episode_steps):
        obs, r, _, _, info = env.step(method.act(obs, "eval"))
        ret, cost = ret + r, cost + int(info["cost"])
        top = min(top, abs(float(np.rad2deg(obs[2]))))
    return {"return": round(ret, 1), "violation_rate": cost / env.episode_steps, "closest_to_upright_deg": round(top, 1)}


def grid(n: int, planner: str, true_reward: bool, seeds: int, out: str | None) -> None:
    overrides = dict(PLANNERS[planner])
    if true_reward:
        overrides["method"] = {"true_reward": True}
    cells = CARTPOLE_SPACE.grid(n)
    print(f"config: grid {n}^3 planner={planner} {overrides} seeds={seeds} threads={torch.get_num_threads()} cpus={os.cpu_count()}")
    rows, t0 = [], time.perf_counter()
    for i, cell in enumerate(cells):
        for s in range(seeds):
            res = oracle_return(dict(cell.params), _seed(s, 2, i), overrides)
            row = {"cell": cell.cell, **{k: round(v, 3) for k, v in cell.params.items()}, "seed": s, **res}
            rows.append(row)
            print(json.dumps(row), flush=True)
    if out:
        with open(out, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    rets = np.array([r["return"] for r in rows])
    print(json.dumps({
        "benchmark": "ceiling_map", "grid": n, "planner": planner, "true_reward": true_reward, "episodes": len(rows),
        "mean_return": round(float(rets.mean()), 1), "feasible_at_100": int((rets >= 100).sum()),
        "violation_rate": round(float(np.mean([r["violation_rate"] for r in rows])), 4),
        "seconds": round(time.perf_counter() - t0, 1),
    }))


def linearise(params: dict[str, float], force: float, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """A and B of the 20 Hz map s' = f(s, u) at upright rest, by central differences of the true RK4."""
    x0 = np.zeros(4)
    A, B = np.zeros((4, 4)), np.zeros((4, 1))
    for k in range(4):
        d = np.zeros(4)
        d[k] = eps
        A[:, k] = (rk4_step(x0 + d, 0.0, params) - rk4_step(x0 - d, 0.0, params)) / (2 * eps)
    B[:, 0] = (rk4_step(x0, eps, params) - rk4_step(x0, -eps, params)) / (2 * eps)
    return A, B


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, iters: int = 5000) -> np.ndarray:
    P = Q.copy()
    for _ in range(iters):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
    return K


def balance(force_mag: float = 10.0, tilt_deg: float = 3.0) -> None:
    print(f"config: LQR at {1 / CONTROL_DT:.0f} Hz, |u| <= {force_mag} N, start upright tilted {tilt_deg} deg, 200 steps")
    out = []
    for l in (0.2, 0.6, 1.0):
        for p_m in (0.2, 1.0) if l != 0.6 else (0.6,):
            for c_m in (0.2, 1.0) if l != 0.6 else (0.6,):
                params = {"l": l, "p_m": p_m, "c_m": c_m}
                A, B = linearise(params, force_mag)
                K = lqr_gain(A, B, np.diag([1.0, 0.1, 10.0, 0.1]), np.array([[0.01]]))
                s = np.array([0.0, 0.0, np.deg2rad(tilt_deg), 0.0])
                held, peak, rew = True, 0.0, 0.0
                for _ in range(200):
                    u = float(np.clip(-(K @ s)[0], -force_mag, force_mag))
                    peak = max(peak, abs(u))
                    s = rk4_step(s, u, params)
                    rew += float(np.exp(-((s[0] - l * np.sin(s[2])) ** 2 + (l - l * np.cos(s[2])) ** 2) / l**2))
                    held &= not bool(state_unsafe(s.astype(np.float32)))
                row = {**params, "held": held, "peak_force": round(peak, 2), "return_from_upright": round(rew, 1),
                       "open_loop_pole": round(float(np.max(np.abs(np.linalg.eigvals(A)))), 3)}
                out.append(row)
                print(json.dumps(row))
    print(json.dumps({"benchmark": "balance", "held": sum(r["held"] for r in out), "of": len(out)}))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--grid", type=int, default=0)
    ap.add_argument("--planner", choices=sorted(PLANNERS), default="study")
    ap.add_argument("--true-reward", action="store_true")
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--out")
    ap.add_argument("--balance", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.balance:
        balance()
    if args.grid:
        grid(args.grid, args.planner, args.true_reward, args.seeds, args.out)
    if not (args.balance or args.grid):
        sys.exit("give --grid N and/or --balance")


if __name__ == "__main__":
    main()
