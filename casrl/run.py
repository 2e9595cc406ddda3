"""The run loop (the paper's Alg. 2 around any method): pretrain -> adapt -> evaluate.

This is the library's one entry point for the CLI and the workers.  It alone decides
the episode schedule, emits metrics and checkpoints, so resume semantics are the same
for every method: after each episode the complete state (models, optimisers, buffers,
RNGs, counters) is saved; a resumed run replays nothing but the episode in flight and
produces the same numbers as an uninterrupted one.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from casrl.buffer import Episode
from casrl.checkpoint import CheckpointStore, encode_state, load_latest
from casrl.config import Config, build_config
from casrl.device import host_info, select_device, set_threads
from casrl.methods.base import Method
from casrl.planning.cem import PlanningStopped
from casrl.planning.mpc import stop_check, throttled
from casrl.pretrain_cache import PretrainCache, decode_entry, encode_entry, pretrain_key
from casrl.registry import disturbance_space, make_env, make_task, method_class
from casrl.sinks import TIMING_METRICS, MetricsSink
from casrl.source import loaded_fingerprint
from casrl.spec import RunSpec

PHASES = ("pretrain", "adapt", "eval")
#: while a control step plans, ``should_stop`` is asked at most this often (``casrl.planning.mpc.throttled``)
PLANNER_POLL_S = 0.2


class RunStopped(Exception):
    """``should_stop()`` asked the run to stop; state up to the last finished episode is saved."""


@dataclass(frozen=True)
class EpisodePlan:
    phase: str
    index: int  # index within the phase
    cell: str | None
    params: dict[str, float]
    env_seed: int


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence(list(parts)).generate_state(1)[0])


def build_schedule(cfg: Config, env: str, seed: int, pretrains: bool) -> list[EpisodePlan]:
    """Every episode of the run, decided up front from the seed alone (no RNG state needed)."""
    space = disturbance_space(env)
    plans: list[EpisodePlan] = []
    if pretrains:
        n_pre = cfg.pretrain.episodes
        for i in range(n_pre):
            plans.append(EpisodePlan("pretrain", i, None, space.nominal(), _seed(seed, 0, i)))
    for i in range(cfg.adapt_episodes):
        params = space.sample(np.random.default_rng(_seed(seed, 1, i, 7)))
        plans.append(EpisodePlan("adapt", i, None, params, _seed(seed, 1, i)))
    ev = cfg.eval
    if ev.mode == "grid":
        cells = space.grid(ev.grid_size, ev.grid_axes)
        i = 0
        for cell in cells:
            for _ in range(ev.episodes_per_cell):
                plans.append(EpisodePlan("eval", i, cell.cell, dict(cell.params), _seed(seed, 2, i)))
                i += 1
    else:
        for i in range(ev.sample_episodes):
            params = space.sample(np.random.default_rng(_seed(seed, 2, i, 8)))
            plans.append(EpisodePlan("eval", i, f"sample-{i}", params, _seed(seed, 2, i)))
    return plans


@dataclass
class _Trace:
    """One episode as it is played: its transitions, return and planning time so far."""

    obs: list[np.ndarray] = field(default_factory=list)
    act: list[np.ndarray] = field(default_factory=list)
    next: list[np.ndarray] = field(default_factory=list)
    unsafe: list[bool] = field(default_factory=list)
    reward: float = 0.0
    plan_s: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)

    def add(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, reward: float, unsafe: bool,
            info: dict[str, Any]) -> None:
        self.obs.append(obs), self.act.append(action), self.next.append(next_obs), self.unsafe.append(unsafe)
        self.reward += float(reward)
        self.info = info


def _plan_action(act: Callable[[], Any], plan: EpisodePlan, should_stop: Callable[[], bool] | None) -> Any:
    if should_stop is not None and should_stop():
        raise RunStopped(f"stopped during {plan.phase} episode {plan.index}")
    try:
        # the planner polls should_stop between CEM iterations and horizon steps too (a few
        # times a second at most): at a large population one control step takes minutes,
        # a cancel must not wait for it
        with stop_check(throttled(should_stop, PLANNER_POLL_S)):
            return act()
    except PlanningStopped:
        raise RunStopped(f"stopped while planning in {plan.phase} episode {plan.index}") from None


def run_episode(
    env: Any, method: Method, plan: EpisodePlan, should_stop: Callable[[], bool] | None
) -> dict[str, Any]:
    start = time.perf_counter()
    obs, _ = env.reset(seed=plan.env_seed, options={"params": plan.params})
    method.reveal(plan.params)
    method.begin_episode(plan.phase)
    trace = _Trace()
    while True:
        t0 = time.perf_counter()
        action = _plan_action(lambda: method.act(obs, plan.phase), plan, should_stop)
        trace.plan_s += time.perf_counter() - t0
        next_obs, reward, terminated, truncated, info = env.step(action)
        unsafe = bool(info["cost"] > 0)
        method.observe(obs, action, next_obs, unsafe)
        trace.add(obs, action, next_obs, reward, unsafe, info)
        obs = next_obs
        if terminated or truncated:
            break
    return _episode_record(env, method, plan, trace, time.perf_counter() - start)


def run_lockstep(
    envs: list[Any], method: Method, plans: list[EpisodePlan], seed: int, should_stop: Callable[[], bool] | None
) -> list[dict[str, Any]]:
    """``eval.lockstep``: the evaluation episodes ``plans`` played together, one ``act_many`` per control step.

    Each episode has its own environment (``envs``) and its own method state
    (:meth:`Method.lockstep_cells`), with a random stream seeded by (seed, evaluation
    index), so its numbers do not depend on which episodes run beside it or on their
    order, up to the float order of the batched matmuls.  An episode that ends leaves the
    batch.  The records come back in schedule order once every episode has ended; a
    stop abandons them all, and a resumed run plays the group again, the same way.
    Wall and planning time are each episode's share of the batch's.
    """
    start = time.perf_counter()
    cells = method.lockstep_cells([_seed(seed, 3, p.index) for p in plans])
    for cell, p in zip(cells, plans):
        method.reveal_cell(cell, p.params)
    obs = [env.reset(seed=p.env_seed, options={"params": p.params})[0] for env, p in zip(envs, plans)]
    traces = [_Trace() for _ in plans]
    active = list(range(len(plans)))
    while active:
        t0 = time.perf_counter()
        here = [cells[i] for i in active]
        batch = np.stack([obs[i] for i in active])
        actions = _plan_action(lambda: method.act_many(here, batch, "eval"), plans[active[0]], should_stop)
        share = (time.perf_counter() - t0) / len(active)
        still = []
        for action, i in zip(actions, active):
            next_obs, reward, terminated, truncated, info = envs[i].step(action)
            unsafe = bool(info["cost"] > 0)
            method.observe_cell(cells[i], obs[i], action, next_obs, unsafe)
            traces[i].add(obs[i], action, next_obs, reward, unsafe, info)
            traces[i].plan_s += share
            obs[i] = next_obs
            if not (terminated or truncated):
                still.append(i)
        active = still
    wall = (time.perf_counter() - start) / len(plans)
    return [_episode_record(env, method, p, t, wall) for env, p, t in zip(envs, plans, traces)]


def _episode_record(env: Any, method: Method, plan: EpisodePlan, trace: _Trace, wall_s: float) -> dict[str, Any]:
    """The episode's metrics record; the method learns from the episode here (after its prediction errors).

    ``wall_s`` is the time the episode was played in; the time spent here, scoring and learning
    from it (g's updates, h's refits), is added to it, so a job's summed ``wall_s`` (its cost)
    counts the learning too.
    """
    t0 = time.perf_counter()
    episode = Episode(
        torch.as_tensor(np.stack(trace.obs), dtype=torch.float32),
        torch.as_tensor(np.stack(trace.act), dtype=torch.float32),
        torch.as_tensor(np.stack(trace.next), dtype=torch.float32),
        torch.as_tensor(trace.unsafe, dtype=torch.bool),
    )
    steps = len(episode)
    mse_safe, mse_unsafe = method.prediction_errors(episode)  # before learning from it
    parts = method.component_errors(episode)
    train_info = method.end_episode(episode, plan.phase)
    wall_s += time.perf_counter() - t0
    violations = int(episode.unsafe.sum())
    info = trace.info
    metrics = {
        "return": trace.reward,
        "violation_rate": violations / steps,
        "violation_count": float(violations),
        "mse_safe": mse_safe,
        "mse_unsafe": mse_unsafe,
        "planning_ms": 1000.0 * trace.plan_s / steps,
        "wall_s": wall_s,
        "steps": float(steps),
        **parts,
        **{k: float(v) for k, v in train_info.items()},
        # the task's own outcome counts (feeding: food delivered and spilled), from the last step's info
        **{k: float(info[k]) for k in getattr(getattr(env, "unwrapped", env), "episode_info_metrics", ())},
    }
    return {"phase": plan.phase, "episode": plan.index, "cell": plan.cell, "params": plan.params, "metrics": metrics}


def _serialize(state: dict[str, Any]) -> bytes:
    """The run state as a checkpoint: tensors and plain data only, sealed with its SHA-256.

    It is read back with ``torch.load(weights_only=True)`` (``casrl.checkpoint``), so it can
    never carry code, and a torn or altered file is detected instead of resumed from.
    """
    return encode_state(state)


def resolve_config(spec: RunSpec) -> Config:
    """The full configuration of a run; raises ValueError/ValidationError on any bad key."""
    cls = method_class(spec.method)
    if cls.envs is not None and spec.env not in cls.envs:
        raise ValueError(f"method {spec.method!r} runs on {list(cls.envs)} only, not {spec.env!r}")
    cfg = build_config(spec.env, spec.preset, cls.preset, spec.overrides, spec.episodes)
    cls.validate_config(cfg)
    return cfg


def run(
    run_spec: RunSpec,
    sink: MetricsSink,
    checkpoint_store: CheckpointStore,
    resume: bool = True,
    should_stop: Callable[[], bool] | None = None,
    on_episode: Callable[[dict[str, Any], int, int], None] | None = None,
    pretrain_cache: PretrainCache | None = None,
) -> dict[str, Any]:
    """Run (or resume) one job: ``run_spec`` -> metrics in ``sink``, state in ``checkpoint_store``.

    With a ``pretrain_cache``, a run that starts from scratch reuses the pre-training of an
    earlier run with the same pre-training (:mod:`casrl.pretrain_cache`), or leaves its own
    there for the next; the summary's ``pretrain_cache_key`` and ``pretrain_cache_hit`` say which
    entry and whether it hit.

    Raises :class:`RunStopped` when ``should_stop`` fires and ``FloatingPointError`` on a
    non-finite loss.  Returns a small summary (per-phase mean return and violation rate).
    """
    library_source = loaded_fingerprint()  # taken before any lazy import: the code this call runs
    cfg = resolve_config(run_spec)
    set_threads(run_spec.threads)
    device = select_device(run_spec.device)
    cls = method_class(run_spec.method)
    task = make_task(run_spec.env, cfg.env.episode_steps)
    def new_env() -> Any:
        return make_env(run_spec.env, cfg.env.episode_steps, **cfg.env.kwargs)

    env = new_env()
    method: Method = cls(cfg, task, device, run_spec.seed)
    schedule = build_schedule(cfg, run_spec.env, run_spec.seed, cls.pretrains)
    fingerprint = json.dumps(
        {"spec": run_spec.model_dump(exclude={"device", "threads"}), "config": cfg.model_dump()}, sort_keys=True
    )

    done = 0
    # the newest checkpoint that verifies (a bad one is set aside), read with weights_only=True
    if resume and (latest := load_latest(checkpoint_store, map_location=device)) is not None:
        state = latest[1]
        if state["fingerprint"] != fingerprint:
            raise ValueError("the checkpoint belongs to a different run specification or configuration")
        method.load_state_dict(state["method"])
        torch.set_rng_state(state["torch_rng"])
        done = state["done"]

    summary: dict[str, list[dict[str, float]]] = {p: [] for p in PHASES}

    def save(k: int) -> None:
        checkpoint_store.save(
            k,
            _serialize({"fingerprint": fingerprint, "done": k, "method": method.state_dict(), "torch_rng": torch.get_rng_state()}),
        )

    resumed_from = done
    n_pre = sum(p.phase == "pretrain" for p in schedule)
    cache: dict[str, Any] | None = None
    if pretrain_cache is not None and n_pre and done == 0 and (sig := method.pretrain_signature()) is not None:
        key = pretrain_key(run_spec.env, run_spec.seed, sig)
        blob = pretrain_cache.get(key)
        entry = decode_entry(blob, key, device) if blob is not None else None
        cache = {"key": key, "hit": entry is not None}
        if entry is not None:
            shared, records = entry
            method.load_pretrain_state(shared)
            method.end_phase("pretrain")
            # the compute was spent by the run that made the entry: this run's cost shows none of it
            replayed = [{**r, "metrics": {**r["metrics"], **{m: 0.0 for m in TIMING_METRICS if m in r["metrics"]}}}
                        for r in records]
            sink.write(replayed)
            save(n_pre)
            done = n_pre
            for i, r in enumerate(replayed):
                summary["pretrain"].append(r["metrics"])
                if on_episode is not None:
                    on_episode(r, i + 1, len(schedule))
    pretrain_records: list[dict[str, Any]] = []
    lockstep = cls.plays_lockstep(cfg)
    try:
        k = done
        while k < len(schedule):
            plan = schedule[k]
            if lockstep and plan.phase == "eval":
                # the evaluation phase ends the schedule: its remaining episodes, together
                group = schedule[k:]
                assert all(p.phase == "eval" for p in group), "evaluation is the last phase"
                envs = [new_env() for _ in group]
                try:
                    records = run_lockstep(envs, method, group, run_spec.seed, should_stop)
                finally:
                    for e in envs:
                        e.close()
            else:
                group, records = [plan], [run_episode(env, method, plan, should_stop)]
            end = k + len(group)
            last_of_phase = end == len(schedule) or schedule[end].phase != plan.phase
            if plan.phase == "pretrain":
                pretrain_records += records
                if last_of_phase and cache is not None and not cache["hit"] and len(pretrain_records) == n_pre:
                    pretrain_cache.put(cache["key"], encode_entry(method.pretrain_state(), pretrain_records))
            if last_of_phase:
                method.end_phase(plan.phase)
            sink.write(records)  # before the checkpoint: a crash in between replays, never loses
            save(end)
            for i, record in enumerate(records):
                summary[plan.phase].append(record["metrics"])
                if on_episode is not None:
                    on_episode(record, k + i + 1, len(schedule))
            k = end
    finally:
        env.close()

    def mean(rows: list[dict[str, float]], key: str) -> float | None:
        return float(np.mean([r[key] for r in rows])) if rows else None

    return {
        "episodes": len(schedule),
        "resumed_from": resumed_from,
        # flat values: the service stores a run's non-per-phase summary keys on the job row
        "pretrain_cache_key": cache["key"] if cache else None,
        "pretrain_cache_hit": cache["hit"] if cache else None,
        # the host that ran this call (the episodes from resumed_from on): float results repeat
        # bit for bit only on the same kind of host, so a record says which kind made it
        **{f"host_{k}": " ".join(v) if isinstance(v, list) else v for k, v in host_info().items()},
        # and which library: a forking worker's preloaded one (casrl.source.load_pinned), else the disk's
        "library_source": library_source,
        **{
            phase: {"episodes": len(rows), "return": mean(rows, "return"), "violation_rate": mean(rows, "violation_rate")}
            for phase, rows in summary.items()
        },
    }
