"""Milliseconds per control step of CASRL's planner at the reference configuration.

Reference: population 500, 20 particles, horizon 20, 5 CEM iterations, context 200,
learned (h + g) and prior (h) rollouts, CVaR.  Models are freshly initialised (speed
does not depend on the weights).  In the same run a plain matmul measures the machine's
attainable GFLOP/s, so the printed ratio survives drift on shared machines.

    python bench/planning.py [--threads 1 2] [--dtype auto float32 bfloat16] [--steps 10] [--device cpu|cuda]

Besides wall-clock ms it reports the process CPU ms per step (less sensitive to other
jobs on a shared machine than wall time; with T threads it is at most T x wall), and a
per-component breakdown from one extra, instrumented control step: the h network
pass, g's query MLP, its cross-attention, its decoder MLP, and everything else
(features, normalisation, sampling noise, rewards, CEM).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import time
from collections import defaultdict
from contextlib import contextmanager

import numpy as np
import torch

from casrl import RunSpec
from casrl.device import cpu_flags, select_device
from casrl.models.planning_decoder import PlanningDecoder
from casrl.models.ensemble import PlanningEnsemble
from casrl.registry import make_env, make_task, method_class
from casrl.run import resolve_config

#: (class, method, component) timed by the breakdown; leaf calls only, so no overlap
COMPONENTS = [
    (PlanningEnsemble, "__call__", "h_pass"),
    (PlanningEnsemble, "deltas", "h_pass"),  # the mean-only snapshot (no block samples h's noise)
    (PlanningDecoder, "queries", "g_query"),
    (PlanningDecoder, "attend", "g_attention"),
    (PlanningDecoder, "head", "g_decoder"),
]


def sync(device: torch.device) -> None:
    """Wait for queued kernels: a CUDA timing without it measures only the launches."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@contextmanager
def timed_components(totals: dict[str, float], device: torch.device = torch.device("cpu")):
    """Accumulate wall seconds spent in each component while the block runs.

    On CUDA every component is synchronised before and after, so the breakdown is
    serialised (slower than the untimed step) and only its shares are meaningful.
    """
    saved = []
    for cls, name, key in COMPONENTS:
        orig = getattr(cls, name)
        saved.append((cls, name, orig))

        def wrapper(*args, _orig=orig, _key=key, **kwargs):
            sync(device)
            t0 = time.perf_counter()
            out = _orig(*args, **kwargs)
            sync(device)
            totals[_key] += time.perf_counter() - t0
            return out

        setattr(cls, name, wrapper)
    try:
        yield totals
    finally:
        for cls, name, orig in saved:
            setattr(cls, name, orig)

REFERENCE = {
    "cem.population": 500, "cem.elites": 50, "cem.iterations": 5,
    "planner.horizon": 20, "planner.particles": 20, "planner.context_size": 200,
}


def matmul_gflops(dtype: torch.dtype, n: int = 10_000, k: int = 128, reps: int = 50,
                  device: torch.device = torch.device("cpu")) -> float:
    a, w = torch.randn(n, k, dtype=dtype, device=device), torch.randn(k, k, dtype=dtype, device=device)
    for _ in range(5):
        a @ w
    sync(device)
    t0 = time.perf_counter()
    for _ in range(reps):
        a @ w
    sync(device)
    return 2 * n * k * k * reps / (time.perf_counter() - t0) / 1e9


def planner_flops(cfg, in_dim: int, obs_dim: int) -> float:
    """Multiply-add FLOPs of the network passes in one control step (dominant cost)."""
    def mlp(sizes):
        return sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))

    rows = cfg.cem.population * cfg.planner.particles  # nominal: every particle, no row shared
    h = mlp([in_dim, *cfg.ensemble.hidden, 2 * obs_dim])
    a = cfg.anp
    query = mlp([in_dim, *a.hidden, a.det_dim])
    attn = 2 * cfg.planner.context_size * a.det_dim
    dec = mlp([a.det_dim + a.latent_dim + in_dim, *a.hidden, 2 * obs_dim])
    per_row = 2 * h + query + attn + dec  # h on learned + prior rows, g on learned rows
    return 2.0 * per_row * rows * cfg.planner.horizon * cfg.cem.iterations


def bench(
    env_name: str, threads: int, dtype: str, steps: int, method: str = "casrl", extra=None, planner: str = "reference",
    device: torch.device = torch.device("cpu"), count_ops: bool = True,
) -> dict:
    torch.set_num_threads(threads)
    if planner == "reference":
        spec = RunSpec(env=env_name, method=method, preset="paper", overrides={**REFERENCE, "planner.dtype": dtype, **(extra or {})})
    else:
        spec = RunSpec(env=env_name, method=method, preset="study", overrides={"planner.dtype": dtype, **(extra or {})})
    cfg = resolve_config(spec)
    task = make_task(env_name)
    env = make_env(env_name)
    m = method_class(method)(cfg, task, device, 0)  # act() returns numpy: every timed step ends synchronised
    # pretend the models are trained so the full h + g path (with prior rollout) runs
    for flag in ("h_trained", "g_ready", "trained"):
        if hasattr(m, flag):
            setattr(m, flag, True)
    obs, _ = env.reset(seed=0)
    m.begin_episode("adapt")
    for _ in range(cfg.planner.context_size):  # a full context of real transitions
        a = np.asarray(env.action_space.sample(), dtype=np.float32)
        nobs, *_ = env.step(a)
        m.observe(obs, a, nobs, False)
        obs = nobs
    m.act(obs, "adapt")  # warm-up (allocations, kernel selection)
    times, cpu = [], []
    for _ in range(steps):
        t0, c0 = time.perf_counter(), time.process_time()
        m.act(obs, "adapt")
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    ms = 1000 * float(np.median(times))
    totals: dict[str, float] = defaultdict(float)
    with timed_components(totals, device) if method.startswith("casrl") else contextlib.nullcontext():
        t0 = time.perf_counter()
        m.act(obs, "adapt")
        total = time.perf_counter() - t0
    breakdown = {k: round(1000 * totals[k], 1) for _, _, k in COMPONENTS}
    breakdown["other"] = round(1000 * total - sum(breakdown.values()), 1)
    ops = None
    if count_ops:  # one more step, profiled: aten operations dispatched (views included), which unlike
        # wall time do not drift with the load on a shared machine
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            m.act(obs, "adapt")
        ops = sum(e.count for e in prof.key_averages())
    # the FLOP model counts h on learned + prior rows and g on learned rows: the CASRL family
    nominal = method.startswith("casrl") and method != "casrl-no-prior" and planner == "reference"
    flops = planner_flops(cfg, m.in_dim, task.obs_dim) if nominal else None
    return {
        "env": env_name, "method": method, "planner": planner, "device": str(device), "threads": threads, "dtype": dtype,
        "compute_dtype": str(m.planner.compute_dtype).replace("torch.", ""),
        "ms_per_step_median": round(ms, 1), "ms_per_step_min": round(1000 * min(times), 1),
        "cpu_ms_per_step_median": round(1000 * float(np.median(cpu)), 1),
        "achieved_gflops": round(flops / (ms / 1000) / 1e9, 1) if flops else None,
        "breakdown_ms": breakdown, "aten_ops_per_step": ops,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--env", default="cartpole")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--dtype", nargs="+", default=["float32", "bfloat16"])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--planner", choices=["reference", "study"], default="reference",
                    help="study also times the reference configuration in the same run, for the ratio")
    ap.add_argument("--reference-steps", type=int, default=2, help="steps of the same-run reference (with --planner study)")
    ap.add_argument("--methods", nargs="+", default=["casrl"],
                    help="model-based methods to time, e.g. casrl casrl-no-prior pets maml")
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (the matmul baseline runs on it too)")
    args = ap.parse_args()
    device = select_device(args.device)
    print(f"config: planner={args.planner} reference={REFERENCE} env={args.env} device={device}")
    print(f"machine: {platform.processor() or platform.machine()}, os.cpu_count()={os.cpu_count()}, torch {torch.__version__}")
    print(f"cpu flags: {' '.join(cpu_flags())}")
    if device.type == "cuda":
        print(f"gpu: {torch.cuda.get_device_name(device)}, torch CUDA {torch.version.cuda}")
    results = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        base = {dt: matmul_gflops(getattr(torch, dt), device=device) for dt in ("float32", "bfloat16")}
        print(f"threads={threads} matmul GFLOP/s: {base}")
        for method in args.methods:
            for dtype in args.dtype:
                r = bench(args.env, threads, dtype, args.steps, method=method, planner=args.planner, device=device)
                r["matmul_gflops_same_dtype"] = round(base[r["compute_dtype"]], 1)
                if r["achieved_gflops"] is not None:
                    r["fraction_of_matmul_peak"] = round(r["achieved_gflops"] / base[r["compute_dtype"]], 3)
                if args.planner == "study":
                    ref = bench(args.env, threads, dtype, args.reference_steps, method=method, planner="reference",
                                device=device, count_ops=False)  # only its ms per step is kept
                    r["reference_ms_per_step_median"] = ref["ms_per_step_median"]
                    r["fraction_of_reference"] = round(r["ms_per_step_median"] / ref["ms_per_step_median"], 4)
                print(r)
                results.append(r)
    best2 = min((r["ms_per_step_median"] for r in results if r["threads"] == 2 and r["method"] == "casrl"), default=None)
    print(json.dumps({"benchmark": "planning", "planner": args.planner, "device": str(device), "cpu_flags": cpu_flags(),
                      "best_ms_2_threads": best2, "results": results}))


if __name__ == "__main__":
    main()
