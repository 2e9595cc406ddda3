"""Feeding-robot benchmark: environment control steps per second on one core, and
CASRL planning milliseconds per control step at this task's dimensions (23-D state,
7-D action) at the reference planner configuration.

Both numbers come with a same-run baseline: the environment bench reports the
CPU-time rate next to the wall-clock rate (shared machines), the planning bench the
plain-matmul GFLOP/s.  The last line is one JSON object.

    python bench/feeding.py [--threads 1 2] [--steps 5]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from planning import REFERENCE, bench, matmul_gflops  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--env-episodes", type=int, default=3)
    args = ap.parse_args()
    print(f"config: planner {REFERENCE} on feeding (obs 23, act 7); env bench {args.env_episodes} episodes x 200 steps")
    print(f"os.cpu_count()={os.cpu_count()}")
    env_proc = subprocess.run(
        [sys.executable, str(HERE / "feeding_env.py"), "--episodes", str(args.env_episodes)],
        capture_output=True, text=True, check=True,
    )
    env_result = json.loads(env_proc.stdout.strip().splitlines()[-1])
    print(f"env: {env_result['control_steps_per_s']} control steps/s wall, "
          f"{env_result['control_steps_per_cpu_s']} per CPU-second (target 250)")
    plans = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        base = {"float32": matmul_gflops(torch.float32), "bfloat16": matmul_gflops(torch.bfloat16)}
        r = bench("feeding", threads, "auto", args.steps)
        r["matmul_gflops_same_dtype"] = round(base[r["compute_dtype"]], 1)
        print(r)
        plans.append(r)
    print(json.dumps({"benchmark": "feeding", "env": env_result, "planning": plans}))


if __name__ == "__main__":
    main()
