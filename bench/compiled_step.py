"""One horizon step of CASRL's study planner, eager against ``torch.compile`` (inductor, CPU).

The study step is dispatch-bound (hundreds of small aten calls per step), which is what
inductor's fusion is for, so this is the measurement the planning-cost issue asks for:
keep compilation where it gives >= 1.3x with results equal to the eager path.  The step
is CASRL's ``JointStep.fn`` (h over learned and prior rows, g's query MLP, attention and
decoder over the learned rows) at the study preset's first population, with a full
context and freshly initialised models (speed does not depend on the weights).  Each
variant is compiled once (static shapes, whole graph), then eager and every compiled
variant are timed alternately in the same process, so drift on a shared machine hits
all of them alike.

    python bench/compiled_step.py [--variants default cpp_wrapper max_autotune] [--rounds 5] [--calls 300]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import torch

from casrl import RunSpec
from casrl.registry import make_env, make_task, method_class
from casrl.run import resolve_config
from casrl.device import cpu_flags  # the ISA flags every bench prints

VARIANTS = {
    "default": {},
    "cpp_wrapper": {"options": {"cpp_wrapper": True}},
    "max_autotune": {"mode": "max-autotune-no-cudagraphs"},
}


def study_step(pop: int):
    """CASRL at the study preset with a full context: (step fn, learned rows per member, states, actions, config)."""
    cfg = resolve_config(RunSpec(env="cartpole", method="casrl", preset="study", overrides={"planner.dtype": "float32"}))
    task, env = make_task("cartpole"), make_env("cartpole")
    m = method_class("casrl")(cfg, task, torch.device("cpu"), 0)
    m.h_trained = m.g_ready = True
    obs, _ = env.reset(seed=0)
    m.begin_episode("adapt")
    for _ in range(cfg.planner.context_size):
        a = np.asarray(env.action_space.sample(), dtype=np.float32)
        nobs, *_ = env.step(a)
        m.observe(obs, a, nobs, False)
        obs = nobs
    step = m.learned_step(m.context())
    layout = m.planner.layout.with_pop(pop)
    rows = layout.rows
    gen = torch.Generator().manual_seed(0)
    both = torch.randn(layout.members, rows + layout.prior_rows, task.obs_dim, generator=gen)
    act = torch.rand(layout.members, rows + layout.prior_rows, task.act_dim, generator=gen) * 2 - 1
    return step.fn, rows, both, act, cfg


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--variants", nargs="+", default=["default", "cpp_wrapper"], choices=sorted(VARIANTS))
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--calls", type=int, default=300)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    with torch.no_grad():
        pop = 80  # the study preset's first iCEM population
        fn, rows, both, act, cfg = study_step(pop)
        print(f"config: study preset, population {pop} (first iCEM iteration), {rows} learned rows per member, "
              f"members {both.shape[0]}, context {cfg.planner.context_size}, fp32, threads {args.threads}")
        print(f"machine: {platform.processor() or platform.machine()}, os.cpu_count()={os.cpu_count()}, torch {torch.__version__}")
        print(f"cpu flags: {' '.join(cpu_flags())}")
        ref = fn(both, act, rows)
        fns, compile_s, max_diff = {"eager": fn}, {}, {}
        for name in args.variants:
            torch._dynamo.reset()
            compiled = torch.compile(fn, dynamic=False, fullgraph=True, **VARIANTS[name])
            t0 = time.perf_counter()
            out = compiled(both, act, rows)
            compile_s[name] = round(time.perf_counter() - t0, 1)
            max_diff[name] = float((out - ref).abs().max())
            fns[name] = compiled
            print(f"{name}: compiled in {compile_s[name]} s, max |compiled - eager| = {max_diff[name]:.2e}", flush=True)
        times: dict[str, list[float]] = {k: [] for k in fns}
        for _ in range(args.rounds):
            for name, f in fns.items():
                t0 = time.perf_counter()
                for _ in range(args.calls):
                    f(both, act, rows)
                times[name].append(1000 * (time.perf_counter() - t0) / args.calls)
    eager = float(np.median(times["eager"]))
    results = {}
    for name, ts in times.items():
        med = float(np.median(ts))
        results[name] = {"ms_per_call_median": round(med, 3), "ms_per_call_rounds": [round(t, 3) for t in ts],
                         "speedup_vs_eager": round(eager / med, 3)}
        if name in compile_s:
            results[name].update(compile_s=compile_s[name], max_abs_diff=max_diff[name])
        print(name, results[name])
    print(json.dumps({"benchmark": "compiled_step", "cpu_flags": cpu_flags(), "threads": args.threads, "results": results}))


if __name__ == "__main__":
    main()
