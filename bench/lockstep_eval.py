"""Evaluation planning in lockstep against in sequence: milliseconds per control step per episode.

Evaluation spends 98 % of its time planning (``docs/data/profile/``), so this times the
planning of one control step, per episode, at a fixed context length:

    sequential   one ``Method.act`` per episode (what ``eval.lockstep: false`` runs)
    lockstep     one ``Method.act_many`` for B episodes (``eval.lockstep: true``)

Each of the B episodes is a cell of the 3 x 3 x 3 cart-pole grid, with its own
environment, stepped by random actions for ``--context`` transitions that both arms
record as the episode's context; then ``--steps`` control steps are planned from the
state reached.  Both arms plan from the same states with the same contexts and the
same model, in the same run, alternating arm by arm (``--rounds``) so drift on a shared
host hits both.

The model is a real one when ``--checkpoint`` names a job's checkpoint taken after its
adaptive phase (a study-preset CASRL job of the probes, say): a trained g takes the
attention's max-shift path on most steps (``docs/data/profile/``), which an untrained
one does not.  Without it, h and g keep their initial weights, marked trained.

    python bench/lockstep_eval.py [--method casrl] [--checkpoint PATH] [--cells 1 3 9 27] [--context 100 200]
                                  [--steps 4] [--rounds 2] [--threads 1] [--set key=value ...] [--profile]

``--profile`` then profiles two lockstep control steps at the last ``--cells`` and ``--context``
(torch's profiler, operators by their own CPU time): where a lockstep step's time goes.

It prints the CPU flags, the configuration, a table and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from casrl import RunSpec
from casrl.checkpoint import decode_state
from casrl.config import parse_set
from casrl.device import set_threads
from casrl.registry import disturbance_space, make_env, make_task, method_class
from casrl.run import _seed, resolve_config
from casrl.device import cpu_flags  # the ISA flags every bench prints


def build(method: str, overrides: dict[str, Any], checkpoint: Path | None) -> tuple[Any, Any]:
    spec = RunSpec(env="cartpole", method=method, seed=0, preset="study", overrides=overrides, threads=1)
    cfg = resolve_config(spec)
    m = method_class(method)(cfg, make_task("cartpole", cfg.env.episode_steps), torch.device("cpu"), 0)
    if checkpoint is not None:
        state = decode_state(checkpoint.read_bytes(), checkpoint.name)
        m.load_state_dict(state["method"])
    else:
        m.h_trained = True
        if hasattr(m, "g_ready"):
            m.g_ready = True
    return m, cfg


def prefill(cfg: Any, cells: int, context: int) -> list[tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray, np.ndarray, bool]]]]:
    """Each cell's state after ``context`` random-action transitions, and those transitions."""
    grid = disturbance_space("cartpole").grid(3)
    out = []
    for b in range(cells):
        env = make_env("cartpole", cfg.env.episode_steps)
        params = dict(grid[b % len(grid)].params)
        obs, _ = env.reset(seed=_seed(0, 2, b), options={"params": params})
        rng = np.random.default_rng(b)
        trans = []
        for _ in range(context):
            act = rng.uniform(-1, 1, size=env.action_space.shape).astype(np.float32)
            nxt, _, term, trunc, info = env.step(act)
            trans.append((obs, act, nxt, bool(info["cost"] > 0)))
            obs = nxt
            if term or trunc:
                obs, _ = env.reset(seed=_seed(0, 2, b, 1), options={"params": params})
        env.close()
        out.append((obs, trans))
    return out


def time_sequential(m: Any, states: list, steps: int) -> float:
    total = 0.0
    for obs, trans in states:
        m.begin_episode("eval")
        for t in trans:
            m.observe(*t)
        t0 = time.perf_counter()
        for _ in range(steps):
            m.act(obs, "eval")
        total += time.perf_counter() - t0
    return 1000.0 * total / (steps * len(states))


def time_lockstep(m: Any, states: list, steps: int) -> float:
    cells = m.lockstep_cells([_seed(0, 3, b) for b in range(len(states))])
    for cell, (_, trans) in zip(cells, states):
        for t in trans:
            m.observe_cell(cell, *t)
    obs = np.stack([o for o, _ in states])
    t0 = time.perf_counter()
    for _ in range(steps):
        m.act_many(cells, obs, "eval")
    return 1000.0 * (time.perf_counter() - t0) / (steps * len(states))


def profile_lockstep(m: Any, states: list) -> None:
    """Operators of two lockstep control steps by their own CPU time (after one warm-up step)."""
    from torch.profiler import ProfilerActivity, profile

    cells = m.lockstep_cells([_seed(0, 3, b) for b in range(len(states))])
    for cell, (_, trans) in zip(cells, states):
        for t in trans:
            m.observe_cell(cell, *t)
    obs = np.stack([o for o, _ in states])
    m.act_many(cells, obs, "eval")
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(2):
            m.act_many(cells, obs, "eval")
    print(f"profile: {len(states)} cells, 2 lockstep control steps")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--method", default="casrl")
    ap.add_argument("--checkpoint", type=Path)
    ap.add_argument("--cells", type=int, nargs="+", default=[1, 3, 9, 27])
    ap.add_argument("--context", type=int, nargs="+", default=[100, 200])
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--profile", action="store_true", help="profile two lockstep steps at the last cells and context")
    args = ap.parse_args()
    set_threads(args.threads)
    overrides = {"eval.lockstep": True, **parse_set(args.set)}
    m, cfg = build(args.method, overrides, args.checkpoint)
    print(f"cpu: {platform.processor() or platform.machine()}  flags: {' '.join(cpu_flags())}  torch {torch.__version__}  "
          f"threads {torch.get_num_threads()}")
    print(f"method {args.method}  preset study  cem {cfg.cem.kind} {cfg.cem.populations()}  horizon {cfg.planner.horizon}  "
          f"particles {cfg.planner.particles}  members {cfg.ensemble.members}  checkpoint {args.checkpoint or 'none (initial weights)'}")
    rows = []
    print(f"{'context':>8} {'cells':>6} {'sequential ms':>14} {'lockstep ms':>12} {'speed-up':>9}   (per control step, per episode)")
    for context in args.context:
        for cells in args.cells:
            states = prefill(cfg, cells, context)
            seq, lock = [], []
            for _ in range(args.rounds):
                seq.append(time_sequential(m, states, args.steps))
                lock.append(time_lockstep(m, states, args.steps))
            s, k = statistics.median(seq), statistics.median(lock)
            rows.append({"context": context, "cells": cells, "sequential_ms": s, "lockstep_ms": k, "speedup": s / k})
            print(f"{context:>8} {cells:>6} {s:>14.1f} {k:>12.1f} {s / k:>8.2f}x", flush=True)
    if args.profile:
        profile_lockstep(m, prefill(cfg, args.cells[-1], args.context[-1]))
    print(json.dumps({"bench": "lockstep_eval", "method": args.method, "checkpoint": str(args.checkpoint or ""),
                      "threads": args.threads, "steps": args.steps, "rounds": args.rounds, "rows": rows}))


if __name__ == "__main__":
    main()
