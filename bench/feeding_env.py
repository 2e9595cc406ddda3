"""Feeding environment throughput on one core: control steps per second under random actions.

The planner never calls the simulator, so env speed bounds only data collection and
evaluation; the target is >= 250 control steps/s (one 200-step episode in < 0.8 s).
Resets are timed separately (snapshot restore vs. full rebuild), as is one render.

Usage: ``python bench/feeding_env.py [--episodes 5] [--substeps 24]``; the last line of
output is a JSON object.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from casrl.envs.feeding import FeedingEnv  # noqa: E402

TARGET_STEPS_PER_S = 250.0


def _pin_one_core() -> str:
    """Run on a single CPU where the OS allows it, so the number is per core."""
    if hasattr(os, "sched_setaffinity"):
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[0]})
        return f"pinned to cpu {cpus[0]}"
    return "not pinned (no sched_setaffinity)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--steps", type=int, default=200, help="control steps per episode")
    ap.add_argument("--substeps", type=int, default=24, help="physics steps per control step")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    torch.set_num_threads(1)
    pinning = _pin_one_core()
    print(f"python {platform.python_version()}, {platform.machine()}, {pinning}")
    print(f"torch.get_num_threads()={torch.get_num_threads()} os.cpu_count()={os.cpu_count()}")
    print(
        f"config: episodes={args.episodes} steps={args.steps} substeps={args.substeps} "
        f"(physics {10 * args.substeps} Hz, control 10 Hz), random uniform actions in [-1, 1]^7"
    )

    env = FeedingEnv(episode_steps=args.steps, substeps=args.substeps)
    rng = np.random.default_rng(args.seed)
    step_time, cpu_time, n_steps = 0.0, 0.0, 0
    for ep in range(args.episodes):
        env.reset(seed=args.seed + ep)
        actions = rng.uniform(-1.0, 1.0, size=(args.steps, 7)).astype(np.float32)
        t0, c0 = time.perf_counter(), time.process_time()
        for a in actions:
            env.step(a)
        step_time += time.perf_counter() - t0
        cpu_time += time.process_time() - c0
        n_steps += args.steps
    steps_per_s = n_steps / step_time
    # CPU time excludes waiting for a core shared with other processes
    cpu_steps_per_s = n_steps / cpu_time

    def per_call_ms(fn, n: int) -> float:
        t0 = time.perf_counter()
        for i in range(n):
            fn(i)
        return (time.perf_counter() - t0) / n * 1e3

    reset_ms = per_call_ms(lambda i: env.reset(seed=i), 50)
    rebuild_env = FeedingEnv(episode_steps=args.steps, substeps=args.substeps, rebuild_on_reset=True)
    rebuild_ms = per_call_ms(lambda i: rebuild_env.reset(seed=i), 5)
    rebuild_env.close()
    render_env = FeedingEnv(render_mode="rgb_array")
    render_env.reset(seed=0)
    render_ms = per_call_ms(lambda i: render_env.render(), 5)
    render_env.close()
    env.close()
    load = os.getloadavg() if hasattr(os, "getloadavg") else None

    print(f"step: {steps_per_s:.0f} control steps/s wall-clock ({1e3 / steps_per_s:.2f} ms/step), "
          f"{steps_per_s * args.substeps:.0f} physics steps/s; {cpu_steps_per_s:.0f} steps/s of CPU time")
    print(f"load average at the end: {load}")
    print(f"reset: {reset_ms:.2f} ms (snapshot restore) vs {rebuild_ms:.1f} ms (rebuild)")
    print(f"render 240x320 TinyRenderer: {render_ms:.1f} ms")
    result = {
        "bench": "feeding_env",
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "pinning": pinning,
        "episodes": args.episodes,
        "steps_per_episode": args.steps,
        "substeps": args.substeps,
        "control_steps_per_s": round(steps_per_s, 1),
        "control_steps_per_cpu_s": round(cpu_steps_per_s, 1),
        "load_average": [round(x, 2) for x in load] if load else None,
        "physics_steps_per_s": round(steps_per_s * args.substeps, 1),
        "target_steps_per_s": TARGET_STEPS_PER_S,
        "ratio_to_target": round(steps_per_s / TARGET_STEPS_PER_S, 3),
        "cpu_ratio_to_target": round(cpu_steps_per_s / TARGET_STEPS_PER_S, 3),
        "reset_restore_ms": round(reset_ms, 3),
        "reset_rebuild_ms": round(rebuild_ms, 2),
        "rebuild_over_restore": round(rebuild_ms / reset_ms, 1),
        "render_ms": round(render_ms, 2),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
