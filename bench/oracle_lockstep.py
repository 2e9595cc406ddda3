"""Lockstep evaluation on the TRUE dynamics against sequential evaluation: the same per-cell distribution?

The oracle (``casrl.methods.oracle``) is the one method whose model has no float-order
question: its rows are the simulator's own RK4, one row at a time, so what lockstep can
change is only each episode's random stream (a lockstep cell draws its CEM noise from
(seed, evaluation index); a sequential episode continues the method's stream).  So the
two modes must give the same distribution of returns on every cell, and any difference
beyond the CEM noise is a lockstep bug.

For each seed, one oracle job's evaluation phase (the 3 x 3 x 3 grid, no adaptive
episodes) runs twice through ``casrl.run``, the code an oracle job runs: sequential
(``eval.lockstep: false``) and lockstep (``eval.lockstep`` and ``method.lockstep``),
interleaved seed by seed so host drift hits both.

The rule, fixed before the first run (``docs/lockstep.md``): lockstep reproduces
sequential when (1) the paired difference of the per-seed mean evaluation return (the
service's unit: one number per seed) has a 95 % interval that holds 0, and (2) a
two-sample Kolmogorov-Smirnov test over every episode's return gives p > 0.05.  Also
printed: the paired difference over (seed, cell), each cell's mean in both modes, how
often the two agree on feasibility (return >= 100, the service's ``CASRL_FEASIBLE_MIN``),
and the CPU seconds per evaluation episode in each mode.

    python bench/oracle_lockstep.py [--seeds 5] [--grid 3] [--set key=value ...]

It prints the CPU flags, the configuration, a table and one JSON line.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from scipy import stats  # noqa: E402

from casrl import RunSpec, run  # noqa: E402
from casrl.checkpoint import MemoryCheckpointStore  # noqa: E402
from casrl.config import parse_set  # noqa: E402
from casrl.sinks import ListSink  # noqa: E402
from casrl.device import cpu_flags  # the ISA flags every bench prints
from service.results.significance import paired  # noqa: E402

FEASIBLE_MIN = 100.0
MODES = {"sequential": {"eval.lockstep": False}, "lockstep": {"eval.lockstep": True, "method.lockstep": True}}


def evaluation(seed: int, overrides: dict[str, Any]) -> tuple[dict[str, float], float]:
    """One oracle job's evaluation returns by cell, and its CPU seconds per evaluation episode."""
    sink = ListSink()
    c0 = time.process_time()
    run(RunSpec(env="cartpole", method="oracle", seed=seed, preset="study", overrides=overrides, threads=1),
        sink, MemoryCheckpointStore())
    cpu = time.process_time() - c0
    evals = [r for r in sink.records if r["phase"] == "eval"]
    return {r["cell"]: float(r["metrics"]["return"]) for r in evals}, cpu / len(evals)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--grid", type=int, default=3, help="cells per axis of the l x p_m x c_m grid")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    torch.set_num_threads(1)
    base = {"adapt_episodes": 0, "eval.mode": "grid", "eval.grid_size": args.grid, **parse_set(args.set)}
    print(f"cpu: {platform.processor() or platform.machine()}; flags: {' '.join(cpu_flags()) or 'unknown'}; "
          f"threads={torch.get_num_threads()} cpus={os.cpu_count()}")
    print(f"config: preset=study method=oracle overrides={base} seeds=0..{args.seeds - 1} modes={MODES}")
    returns: dict[str, dict[int, dict[str, float]]] = {m: {} for m in MODES}
    cpu: dict[str, list[float]] = {m: [] for m in MODES}
    evaluation(0, {**base, "eval.grid_size": 2, **MODES["lockstep"]})  # numba's compile, outside the timings
    for seed in range(args.seeds):
        for mode, extra in MODES.items():
            returns[mode][seed], c = evaluation(seed, {**base, **extra})
            cpu[mode].append(c)
        print(f"seed {seed}: sequential {np.mean(list(returns['sequential'][seed].values())):.1f}, "
              f"lockstep {np.mean(list(returns['lockstep'][seed].values())):.1f} mean return; "
              f"cpu s/episode {cpu['sequential'][-1]:.2f} / {cpu['lockstep'][-1]:.2f}", flush=True)
    seeds, cells = list(range(args.seeds)), sorted(returns["sequential"][0])
    seq = np.array([[returns["sequential"][s][c] for c in cells] for s in seeds])
    lock = np.array([[returns["lockstep"][s][c] for c in cells] for s in seeds])

    per_seed = paired({s: float(lock[i].mean()) for i, s in enumerate(seeds)},
                      {s: float(seq[i].mean()) for i, s in enumerate(seeds)}).as_dict()
    # every (seed, cell) episode as its own pair: the same paired test, over 135 pairs instead of 5
    per_episode = paired(dict(enumerate(lock.ravel().tolist())), dict(enumerate(seq.ravel().tolist()))).as_dict()
    ks = stats.ks_2samp(lock.ravel(), seq.ravel())
    feasible_agree = float(np.mean((lock >= FEASIBLE_MIN) == (seq >= FEASIBLE_MIN)))
    print(f"\n{'cell':>8s} {'sequential':>11s} {'lockstep':>9s} {'difference':>11s}")
    for j, c in enumerate(cells):
        print(f"{c:>8s} {seq[:, j].mean():11.1f} {lock[:, j].mean():9.1f} {lock[:, j].mean() - seq[:, j].mean():+11.1f}")
    same = bool(per_seed["ci_low"] is not None and per_seed["ci_low"] <= 0.0 <= per_seed["ci_high"] and ks.pvalue > 0.05)
    out = {
        "benchmark": "oracle_lockstep", "seeds": args.seeds, "cells": len(cells), "overrides": base,
        "mean_return": {"sequential": round(float(seq.mean()), 2), "lockstep": round(float(lock.mean()), 2)},
        "per_seed_paired": per_seed,
        "per_episode_paired": per_episode,
        "ks": {"statistic": round(float(ks.statistic), 4), "p": round(float(ks.pvalue), 4)},
        "feasibility_agreement": round(feasible_agree, 3),
        "max_cell_abs_difference": round(float(np.abs(lock.mean(0) - seq.mean(0)).max()), 2),
        "cpu_s_per_eval_episode": {m: round(float(np.mean(v)), 3) for m, v in cpu.items()},
        "cpu_ratio_lockstep_over_sequential": round(float(np.mean(cpu["lockstep"]) / np.mean(cpu["sequential"])), 3),
        "rule": "same distribution when the per-seed paired 95 % interval holds 0 and KS p > 0.05",
        "same_distribution": same,
    }
    print(json.dumps(out, default=str))


if __name__ == "__main__":
    main()
