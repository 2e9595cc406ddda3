"""A stop request lands within a fraction of a control step, however large the CEM population.

The run loop polls ``should_stop`` between environment steps; one control step at a large
population is many CEM iterations of many horizon steps each, so the planner itself must
poll it (between iterations and between horizon steps).  These tests run the real loop
(``run_episode``) on the real cart-pole with a population that makes one control step
take many seconds, flip the stop flag while it plans, and time how long the loop takes to
give up.  A never-firing check must not change a single number.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch

from casrl import RunSpec, RunStopped, resolve_config
from casrl.planning.cem import PlanningStopped
from casrl.planning.mpc import stop_check
from casrl.registry import make_env, make_task, method_class
from casrl.run import EpisodePlan, run_episode

#: how long after the stop request the loop may still run: a few horizon steps at this size
STOP_BOUND_S = 2.0
#: one control step at this size is 50 CEM iterations of 8 horizon steps over up to 120,000 rows
#: (0.1-1 s per iteration on one core); a stop that waited for it would take far longer
BIG = {"cem.population": 30_000, "cem.iterations": 50, "env.episode_steps": 5}


def _method(name: str, overrides: dict[str, object]):  # type: ignore[no-untyped-def]
    spec = RunSpec(env="cartpole", method=name, overrides=overrides)
    cfg = resolve_config(spec)
    task = make_task("cartpole", cfg.env.episode_steps)
    return cfg, method_class(name)(cfg, task, torch.device("cpu"), 0)


class _StopLater:
    """``should_stop`` whose stop is requested ``delay_s`` after its first poll, by a timer thread.

    The request's time is the timer's, not that of the poll that sees it: that gap is the
    latency measured.
    """

    def __init__(self, delay_s: float) -> None:
        self.delay_s = delay_s
        self.requested_at: float | None = None
        self.polls = 0
        self._flag = threading.Event()
        self._timer: threading.Timer | None = None

    def _request(self) -> None:
        self.requested_at = time.monotonic()
        self._flag.set()

    def __call__(self) -> bool:
        self.polls += 1
        if self._timer is None:
            self._timer = threading.Timer(self.delay_s, self._request)
            self._timer.daemon = True
            self._timer.start()
        return self._flag.is_set()


@pytest.mark.parametrize("method", ["casrl", "maml"])  # maml calls its planner itself, not through ModelBasedMethod
def test_stop_lands_within_a_bound_while_planning_at_a_large_population(method: str) -> None:
    cfg, m = _method(method, BIG)
    env = make_env("cartpole", cfg.env.episode_steps)
    plan = EpisodePlan("adapt", 0, None, {}, 1)
    stop = _StopLater(delay_s=0.5)
    try:
        with pytest.raises(RunStopped):
            run_episode(env, m, plan, stop)
    finally:
        env.close()
    stopped_at = time.monotonic()
    assert stop.requested_at is not None
    latency = stopped_at - stop.requested_at
    assert latency < STOP_BOUND_S, f"stopped {latency:.1f} s after the request"
    # it stopped inside the first control step, not between environment steps
    assert stop.polls > 2


def test_a_stop_check_that_never_fires_changes_no_number() -> None:
    """Same actions, same warm start and the same RNG state with and without the check."""
    small = {"cem.population": 60, "cem.iterations": 3, "env.episode_steps": 5}
    results = []
    for check in (None, lambda: False):
        cfg, m = _method("casrl", small)
        m.begin_episode("adapt")
        obs = np.linspace(-0.3, 0.3, m.task.obs_dim).astype(np.float32)
        with stop_check(check):
            actions = [m.act(obs, "adapt") for _ in range(3)]
        results.append((actions, m.planner.cem.warm.clone(), m.generator.get_state().clone()))
    (a0, w0, g0), (a1, w1, g1) = results
    assert all(np.array_equal(x, y) for x, y in zip(a0, a1))
    assert torch.equal(w0, w1) and torch.equal(g0, g1)


def test_a_fired_check_raises_before_any_iteration_and_keeps_the_warm_start() -> None:
    """A stop abandons the plan: no action, and the CEM warm start of the last plan is kept."""
    cfg, m = _method("pets", {"cem.population": 40, "env.episode_steps": 5})
    m.begin_episode("adapt")
    obs = np.zeros(m.task.obs_dim, dtype=np.float32)
    m.act(obs, "adapt")
    warm = m.planner.cem.warm.clone()
    flag = threading.Event()
    flag.set()
    with stop_check(flag.is_set), pytest.raises(PlanningStopped):
        m.act(obs, "adapt")
    assert torch.equal(m.planner.cem.warm, warm)
