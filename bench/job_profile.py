"""Where a whole job's time goes: wall and CPU seconds per phase and per component.

One job runs through the library's real entry point (``casrl.run`` with a JSONL sink and a
directory checkpoint store, as ``casrl train`` runs it).  The components are timed by
wrapping the methods the run loop calls, here in the bench and only for the duration of
the run, so the library's hot path carries no instrumentation:

    planning         Method.act (context encoding, the planner; in pre-training also the random actions)
    g_updates        CASRL.train_g (g's ELBO steps; the count of updates is recorded too)
    h_fits           ModelBasedMethod.fit_h
    metrics          Method.prediction_errors (CASRL: the causal-context one-step errors of h + g)
    env_steps        the environment's step
    checkpoint       the run loop's checkpoint encoding (state_dict + seal) and the store's save
    sink_write       the sink's write
    other            the rest of each episode's wall time (the loop's own bookkeeping, end_episode's
                     caching of g's inputs, the episode's tensors)

Timing is exclusive: a component called inside another (train_g inside end_phase) is
counted once, in the innermost one.  CPU time is the process's (``time.process_time``),
less sensitive than wall time to other jobs on a shared machine.

A whole study-preset job is about a core-hour, so the default is a shortened schedule
(2 random + 1 MPC + 1 constrained MPC pre-training episodes, 4 adaptive, a 2^3 grid =
8 evaluation episodes) at the study preset's per-episode settings, and the per-episode
costs are extrapolated to the study's schedule (15 pre-training, 20 adaptive, 27
evaluation episodes).  The one setting that does not carry over is g's updates per
adaptive episode (``max(updates_per_episode, ceil(min_total_updates / adapt_episodes))``:
750 at 4 adaptive episodes, 150 at 20), so g's adaptive cost is extrapolated per update.
Pre-training is extrapolated per episode of each kind; h's fits grow with the data (in
pre-training, and in PETS's adaptive episodes, where h is refitted after each), so those
parts are lower bounds.

    python bench/job_profile.py [--method casrl pets] [--set key=value ...] [--threads 1] [--out DIR]

It prints the CPU flags, the configuration, a table per method and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch

import importlib

import casrl
from casrl import RunSpec
from casrl.checkpoint import DirectoryCheckpointStore
from casrl.config import parse_set
from casrl.registry import make_env, method_class
from casrl.run import build_schedule, resolve_config
from casrl.sinks import JsonlSink
from casrl.device import cpu_flags  # the ISA flags every bench prints

#: the run loop's module (the package's ``casrl.run`` attribute is the function of that name)
run_module = importlib.import_module("casrl.run")

COMPONENTS = ("planning", "g_updates", "h_fits", "metrics", "env_steps", "checkpoint", "sink_write", "other")

#: the shortened schedule: the study preset's per-episode settings, fewer episodes
SHORT = [
    "adapt_episodes=4", "eval.mode=grid", "eval.grid_size=2",
    "pretrain.random_episodes=2", "pretrain.mpc_episodes=1", "pretrain.constrained_mpc_episodes=1",
]
#: the study's schedule (examples/paper-cartpole.yaml at the study preset)
STUDY = {"random": 5, "mpc": 5, "constrained_mpc": 5, "adapt": 20, "eval": 27}


class Timers:
    """Exclusive wall/CPU seconds per (phase, episode, component), kept by a stack of open calls."""

    def __init__(self) -> None:
        self.wall: dict[tuple[str, int, str], float] = defaultdict(float)
        self.cpu: dict[tuple[str, int, str], float] = defaultdict(float)
        self.calls: dict[tuple[str, int, str], int] = defaultdict(int)
        self.g_updates: dict[tuple[str, int], int] = defaultdict(int)
        self.episode: tuple[str, int] = ("setup", 0)
        self._stack: list[list[float]] = []  # per open call: [child wall, child cpu]

    def wrap(self, fn: Callable[..., Any], component: str) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            self._stack.append([0.0, 0.0])
            w0, c0 = time.perf_counter(), time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                w, c = time.perf_counter() - w0, time.process_time() - c0
                child_w, child_c = self._stack.pop()
                key = (*self.episode, component)
                self.wall[key] += w - child_w
                self.cpu[key] += c - child_c
                self.calls[key] += 1
                if self._stack:
                    self._stack[-1][0] += w
                    self._stack[-1][1] += c

        return timed


@contextmanager
def patched(obj: Any, name: str, value: Any) -> Iterator[None]:
    """Set ``obj.name`` for the block and put the original back afterwards."""
    had = name in vars(obj) if isinstance(obj, type) else False
    orig = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        if had or not isinstance(obj, type):
            setattr(obj, name, orig)
        else:
            delattr(obj, name)


def profile_job(spec: RunSpec, out: Path) -> dict[str, Any]:
    """Run one job through ``casrl.run`` with every component wrapped; per-episode timings."""
    cfg = resolve_config(spec)
    cls = method_class(spec.method)
    schedule = build_schedule(cfg, spec.env, spec.seed, cls.pretrains)
    timers = Timers()
    env_cls = type(make_env(spec.env, cfg.env.episode_steps, **cfg.env.kwargs))
    sink = JsonlSink(out / "metrics.jsonl")
    store = DirectoryCheckpointStore(out / "checkpoints")
    sink.write = timers.wrap(sink.write, "sink_write")  # type: ignore[method-assign]
    store.save = timers.wrap(store.save, "checkpoint")  # type: ignore[method-assign]
    patches = [
        (cls, "act", timers.wrap(cls.act, "planning")),
        (cls, "prediction_errors", timers.wrap(cls.prediction_errors, "metrics")),
        (env_cls, "step", timers.wrap(env_cls.step, "env_steps")),
        (run_module, "_serialize", timers.wrap(run_module._serialize, "checkpoint")),
    ]
    if hasattr(cls, "fit_h"):
        patches.append((cls, "fit_h", timers.wrap(cls.fit_h, "h_fits")))
    if hasattr(cls, "train_g"):
        train_g = timers.wrap(cls.train_g, "g_updates")

        def counted(self: Any, episodes: list, updates: int) -> dict[str, float]:
            timers.g_updates[timers.episode] += updates if episodes else 0
            return train_g(self, episodes, updates)

        patches.append((cls, "train_g", counted))
    # the episode a timing belongs to: the loop calls run_episode once per planned episode,
    # and the learning, sink write and checkpoint after it belong to that episode too
    episode_wall: dict[tuple[str, int], float] = {}
    episode_cpu: dict[tuple[str, int], float] = {}
    orig_run_episode = run_module.run_episode
    marks: dict[str, float] = {}

    def close_episode() -> None:
        if "wall" in marks:
            episode_wall[timers.episode] = time.perf_counter() - marks["wall"]
            episode_cpu[timers.episode] = time.process_time() - marks["cpu"]

    def run_episode(env: Any, method: Any, plan: Any, should_stop: Any) -> dict[str, Any]:
        close_episode()
        timers.episode = (plan.phase, plan.index)
        marks["wall"], marks["cpu"] = time.perf_counter(), time.process_time()
        return orig_run_episode(env, method, plan, should_stop)

    patches.append((run_module, "run_episode", run_episode))
    w0, c0 = time.perf_counter(), time.process_time()
    with _all(patches):
        casrl.run(spec, sink, store, resume=False)
    close_episode()
    total_wall, total_cpu = time.perf_counter() - w0, time.process_time() - c0

    episodes = []
    for plan in schedule:
        key = (plan.phase, plan.index)
        row: dict[str, Any] = {"phase": plan.phase, "index": plan.index, "kind": _kind(cfg, plan),
                               "wall_s": episode_wall.get(key, 0.0), "cpu_s": episode_cpu.get(key, 0.0),
                               "g_updates": timers.g_updates.get(key, 0), "cpu": {}, "wall": {}}
        for comp in COMPONENTS[:-1]:
            row["cpu"][comp] = timers.cpu.get((*key, comp), 0.0)
            row["wall"][comp] = timers.wall.get((*key, comp), 0.0)
        row["cpu"]["other"] = row["cpu_s"] - sum(row["cpu"].values())
        row["wall"]["other"] = row["wall_s"] - sum(row["wall"].values())
        episodes.append(row)
    return {"method": spec.method, "total_wall_s": total_wall, "total_cpu_s": total_cpu, "episodes": episodes,
            "setup_cpu_s": total_cpu - sum(e["cpu_s"] for e in episodes)}


@contextmanager
def _all(patches: list[tuple[Any, str, Any]]) -> Iterator[None]:
    if not patches:
        yield
        return
    (obj, name, value), rest = patches[0], patches[1:]
    with patched(obj, name, value), _all(rest):
        yield


def _kind(cfg: Any, plan: Any) -> str:
    """The episode's kind: pre-training splits into random, MPC and constrained MPC episodes."""
    if plan.phase != "pretrain":
        return plan.phase
    pre = cfg.pretrain
    if plan.index < pre.random_episodes:
        return "random"
    return "mpc" if plan.index < pre.random_episodes + pre.mpc_episodes else "constrained_mpc"


def study_updates(cfg: Any) -> tuple[int, int]:
    """g's updates per adaptive episode at the study's 20 adaptive episodes, and g_0's pre-training updates."""
    ac = cfg.anp
    return max(ac.updates_per_episode, -(-ac.min_total_updates // STUDY["adapt"])), ac.pretrain_updates


def extrapolate(result: dict[str, Any], cfg: Any) -> dict[str, Any]:
    """Per-episode CPU seconds by kind and component, scaled to the study's schedule.

    g's adaptive updates are scaled per update (the shortened schedule runs more of them per
    episode); every other component is scaled per episode of its kind.
    """
    per_update, _ = study_updates(cfg)
    by_kind: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for e in result["episodes"]:
        by_kind[e["kind"]].append(e)
    per_episode: dict[str, dict[str, float]] = {}
    study: dict[str, dict[str, float]] = {}
    for kind, rows in by_kind.items():
        n = len(rows)
        comp = {c: sum(r["cpu"][c] for r in rows) / n for c in COMPONENTS}
        upd = sum(r["g_updates"] for r in rows)
        if kind == "adapt" and upd:
            g_per_update = sum(r["cpu"]["g_updates"] for r in rows) / upd
            comp["g_updates"] = g_per_update * per_update
            comp["g_update_ms"] = 1000 * g_per_update
        comp["episode"] = sum(v for c, v in comp.items() if c in COMPONENTS)
        per_episode[kind] = comp
        study[kind] = {c: v * STUDY[kind] for c, v in comp.items() if c in COMPONENTS or c == "episode"}
    phase_of = {"random": "pretrain", "mpc": "pretrain", "constrained_mpc": "pretrain", "adapt": "adapt", "eval": "eval"}
    phases: dict[str, float] = defaultdict(float)
    for kind, comp in study.items():
        phases[phase_of[kind]] += comp["episode"]
    return {"per_episode_cpu_s": per_episode, "study_cpu_s": study, "study_phase_cpu_s": dict(phases),
            "study_core_hours": sum(phases.values()) / 3600, "study_g_updates_per_adapt_episode": per_update}


def table(result: dict[str, Any], ext: dict[str, Any]) -> str:
    kinds = [k for k in ("random", "mpc", "constrained_mpc", "adapt", "eval") if k in ext["per_episode_cpu_s"]]
    scaled = "g_update_ms" in ext["per_episode_cpu_s"].get("adapt", {})
    note = f"; adapt's g_updates at the study's {ext['study_g_updates_per_adapt_episode']} updates per episode" if scaled else ""
    lines = [f"{result['method']}: CPU s per episode (measured{note})",
             "| component | " + " | ".join(kinds) + " |", "|---" * (len(kinds) + 1) + "|"]
    for comp in (*COMPONENTS, "episode"):
        lines.append(f"| {comp} | " + " | ".join(f"{ext['per_episode_cpu_s'][k][comp]:.2f}" for k in kinds) + " |")
    lines.append("study schedule, CPU s per phase: " + ", ".join(f"{p} {v:.0f}" for p, v in ext["study_phase_cpu_s"].items())
                 + f"; {ext['study_core_hours']:.2f} core-hours")
    return "\n".join(lines)


def code_commit() -> str:
    """The commit of the checkout whose ``casrl`` ran (which code a profile measured, without a machine's path)."""
    import subprocess

    root = Path(casrl.__file__).resolve().parents[1]
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return out.stdout.strip() or "unknown"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="cartpole")
    ap.add_argument("--method", nargs="+", default=["casrl", "pets"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", default="study")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="extra override key=value (after the short schedule)")
    ap.add_argument("--full", action="store_true", help="the preset's own schedule instead of the shortened one")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None, help="where the jobs' metrics and checkpoints go (default: a temporary folder)")
    args = ap.parse_args()

    overrides = parse_set(([] if args.full else SHORT) + args.sets)
    print(f"casrl: {Path(casrl.__file__).parent}  torch {torch.__version__}  {platform.processor() or platform.machine()}")
    print(f"cpu flags: {' '.join(cpu_flags())}  threads: {args.threads}")
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for method in args.method:
            spec = RunSpec(env=args.env, method=method, seed=args.seed, preset=args.preset, overrides=overrides,
                           threads=args.threads)
            cfg = resolve_config(spec)
            print(f"config {method}: {json.dumps(cfg.model_dump(), sort_keys=True)}")
            out = (args.out or Path(tmp)) / method
            res = profile_job(spec, out)
            ext = extrapolate(res, cfg)
            print(table(res, ext), flush=True)
            results.append({**res, "extrapolated": ext})
    print(json.dumps({"benchmark": "job_profile", "commit": code_commit(), "torch": torch.__version__,
                      "cpu_flags": cpu_flags(), "threads": args.threads, "preset": args.preset, "env": args.env,
                      "seed": args.seed, "overrides": overrides, "extrapolated_to": STUDY, "shortened": not args.full,
                      "results": results}))


if __name__ == "__main__":
    main()
