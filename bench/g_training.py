"""Is g trained to the end of what its data hold? g trained further from a job's checkpoint, scored on fresh episodes.

    python bench/g_training.py RUN_DIR [--cells "l=1.0,p_m=0.2,c_m=1.0" ...] [--extra 0 2500 5000 10000]
                               [--seed 100] [--episodes-per-cell 1] [--set anp.residual_targets=true]

``RUN_DIR`` is laid out as for ``bench/constraint_audit.py`` (``config.json`` with the job's run spec,
and ``checkpoints/``); the latest checkpoint is read, normally the one taken when adaptation ended.
For each cell, the oracle (the planner on the true dynamics) drives fresh episodes, so every
checkpoint is scored on the same states and actions, which neither h nor g has seen. Then g
takes its ordinary updates (``CASRL.train_g``: the run's batch draws, optimiser and replay as the
checkpoint left them) up to each ``--extra`` count in turn, and after each the one-step error
of h alone and of h + g (g with the causal context, as the run's metric scores it) is measured
on those episodes, overall on the safe transitions and per region of the pole.

``--set KEY=VALUE`` lays config overrides over the run's before g trains further: the same
checkpoint trained on under another training option (``anp.residual_targets``), against the
same command without it.

What it can show: if h + g's error keeps falling as g trains on the data it already has, g was
stopped short (its update budget binds); if it is flat, more updates alone will not help and
the limit is g's data or capacity. It says nothing about closed-loop returns: a run with more
updates would also gather other data. The last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from casrl.buffer import Episode  # noqa: E402
from casrl.methods.casrl import CASRL  # noqa: E402
from casrl.methods.oracle import Oracle  # noqa: E402
from casrl.registry import make_env  # noqa: E402

from constraint_audit import load, parse_sets  # noqa: E402


def parse_cell(text: str) -> dict[str, float]:
    try:
        return {k: float(v) for k, v in (kv.split("=") for kv in text.split(","))}
    except ValueError:
        raise SystemExit(f"--cells {text!r}: want name=value,name=value") from None


def oracle_episode(cfg, task, env_name: str, params: dict[str, float], seed: int) -> tuple[Episode, float]:
    """One episode of the oracle at ``params`` from ``seed``: what the models are scored on."""
    env = make_env(env_name, cfg.env.episode_steps)
    driver = Oracle(cfg, task, torch.device("cpu"), seed)
    driver.reveal(params)
    driver.begin_episode("eval")
    obs, _ = env.reset(seed=seed, options={"params": params})
    o_l, a_l, n_l, u_l, total = [], [], [], [], 0.0
    for _ in range(env.episode_steps):
        action = driver.act(obs, "eval")
        nxt, reward, term, trunc, info = env.step(action)
        o_l.append(obs), a_l.append(action), n_l.append(nxt), u_l.append(bool(info["cost"] > 0))
        total += float(reward)
        obs = nxt
        if term or trunc:
            break
    ep = Episode(*(torch.as_tensor(np.stack(x), dtype=torch.float32) for x in (o_l, a_l, n_l)),
                 torch.as_tensor(u_l, dtype=torch.bool))
    return ep, total


def scores(m: CASRL, task, episodes: list[Episode]) -> dict[str, dict[str, float]]:
    """h's and h + g's one-step MSE on the safe transitions, overall and per region, pooled over ``episodes``."""
    out: dict[str, dict[str, float]] = {}
    parts: dict[str, list[tuple[int, float, float]]] = {}
    for ep in episodes:
        n_safe = int((~ep.unsafe).sum())
        parts.setdefault("all", []).append((n_safe, m.h_prediction_errors(ep)[0], m.prediction_errors(ep)[0]))
        for region, mask in task.regions(ep.obs).items():
            keep = mask & ~ep.unsafe
            if bool(keep.any()):
                sub = Episode(ep.obs, ep.act, ep.next_obs, ~keep)  # the "unsafe" slot masks what is left out
                parts.setdefault(region, []).append((int(keep.sum()), m.h_prediction_errors(sub)[0], m.prediction_errors(sub)[0]))
    for region, rows in parts.items():
        n = sum(k for k, _, _ in rows)
        if n:
            out[region] = {"n": n, "h": sum(k * h for k, h, _ in rows) / n, "h+g": sum(k * hg for k, _, hg in rows) / n}
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--cells", nargs="+", default=["l=1.0,p_m=0.2,c_m=1.0", "l=1.0,p_m=0.6,c_m=0.6",
                                                   "l=0.6,p_m=0.6,c_m=0.6"])
    ap.add_argument("--extra", type=int, nargs="+", default=[0, 2500, 5000, 10000],
                    help="g's further updates at which to score, increasing")
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--episodes-per-cell", type=int, default=1)
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                    help="config overrides laid over the run's before g trains further (e.g. anp.residual_targets=true)")
    args = ap.parse_args()
    if args.extra != sorted(set(args.extra)) or args.extra[0] < 0:
        ap.error("--extra: increasing counts from 0 or more")
    torch.set_num_threads(1)
    sets = parse_sets(args.set)
    spec, cfg, task, m, done = load(args.run_dir, sets)
    if not isinstance(m, CASRL) or not m.g_ready:
        raise SystemExit("the check needs a CASRL-family checkpoint with a trained g")
    cells = [parse_cell(c) for c in args.cells]
    print(f"# host: {platform.processor() or platform.machine()}, torch {torch.__version__}, 1 thread")
    print(f"# run {args.run_dir}: {spec.method} seed {spec.seed}, episodes done {done}, "
          f"g's updates per episode {cfg.anp.updates_per_episode}, replay {len(m.replay)} episodes"
          + (f", with {sets}" if sets else ""))
    fresh: dict[str, list[Episode]] = {}
    for params in cells:
        name = ",".join(f"{k}={v:g}" for k, v in params.items())
        runs = [oracle_episode(cfg, task, spec.env, params, args.seed + i) for i in range(args.episodes_per_cell)]
        fresh[name] = [ep for ep, _ in runs]
        print(f"# {name}: oracle returns {[round(r, 1) for _, r in runs]}")
    table: dict[int, dict[str, dict[str, dict[str, float]]]] = {}
    trained, seconds = 0, 0.0
    for extra in args.extra:
        t0 = time.process_time()
        m.train_g(m.replay.episodes, extra - trained)
        seconds += time.process_time() - t0
        trained = extra
        table[extra] = {name: scores(m, task, eps) for name, eps in fresh.items()}
        for name, per in table[extra].items():
            row = "  ".join(f"{r} h {v['h']:.5f} h+g {v['h+g']:.5f} (n={v['n']})" for r, v in per.items())
            print(f"+{extra:6d} updates  {name}: {row}")
    print(json.dumps({"benchmark": "g_training", "run": str(args.run_dir), "method": spec.method, "seed": spec.seed,
                      "episodes_done": done, "sets": sets, "cells": list(fresh), "extra_updates": args.extra,
                      "update_cpu_s": seconds, "mse": {str(k): v for k, v in table.items()}}))


if __name__ == "__main__":
    main()
