"""The oracle: the planner on the true dynamics, on every method's episode schedule."""

import numpy as np
import pytest
import torch

from casrl import RunSpec, run
from casrl.checkpoint import MemoryCheckpointStore
from casrl.envs.cartpole_dynamics import CartPoleDynamics, rk4_rows_torch
from casrl.envs.cartpole_swingup import CartPoleSwingUpEnv, rk4_step
from casrl.registry import make_task, method_class
from casrl.run import build_schedule, resolve_config, run_episode
from casrl.sinks import ListSink

TINY = {"env.episode_steps": 10, "eval.grid_size": {"l": 2, "p_m": 1, "c_m": 1}, "adapt_episodes": 3}


def _random_rows(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    states = rng.normal(0.0, 1.0, size=(n, 4)) * np.array([1.0, 2.0, 3.0, 5.0])
    return states, rng.uniform(-1.0, 1.0, size=(n, 1))


@pytest.mark.parametrize("backend", ["cpu", "torch"])
def test_true_dynamics_match_the_environment_over_a_horizon(backend):
    params = {"l": 0.2, "p_m": 1.0, "c_m": 0.2}  # the stiff corner of T_adapt
    states, _ = _random_rows(16, 0)
    acts = np.random.default_rng(1).uniform(-1.0, 1.0, size=(7, 16, 1))
    dyn = CartPoleDynamics(force_mag=12.0, substeps=10, backend=backend)
    dyn.set_params(params)
    traj = dyn.trajectory(torch.as_tensor(states), torch.as_tensor(acts)).numpy()
    expect = [states]
    for t in range(7):
        expect.append(np.stack([rk4_step(s, 12.0 * a[0], params) for s, a in zip(expect[-1], acts[t])]))
    np.testing.assert_allclose(traj, np.stack(expect), rtol=0, atol=1e-9)
    # one step through the plain torch function agrees too
    one = rk4_rows_torch(torch.as_tensor(states), torch.as_tensor(12.0 * acts[0, :, 0]), params)
    np.testing.assert_allclose(one.numpy(), expect[1], rtol=0, atol=1e-12)


def test_the_oracle_meets_the_same_draws_as_a_learning_method():
    """Same seed, same schedule: every adaptive and evaluation episode has the same hidden
    parameters and the same start state for the oracle and for PETS (which pre-trains)."""
    oracle, pets = (RunSpec(env="cartpole", method=m, seed=3, preset="smoke", overrides=TINY) for m in ("oracle", "pets"))
    so = build_schedule(resolve_config(oracle), "cartpole", 3, method_class("oracle").pretrains)
    sp = build_schedule(resolve_config(pets), "cartpole", 3, method_class("pets").pretrains)
    assert not any(p.phase == "pretrain" for p in so) and any(p.phase == "pretrain" for p in sp)
    assert [(p.phase, p.index, p.cell, p.params, p.env_seed) for p in so] == [
        (p.phase, p.index, p.cell, p.params, p.env_seed) for p in sp if p.phase != "pretrain"]
    # and the runs' records carry those parameters, episode for episode
    a, b = ListSink(), ListSink()
    run(oracle, a, MemoryCheckpointStore())
    run(pets, b, MemoryCheckpointStore())
    key = lambda r: (r["phase"], r["episode"], r["cell"], r["params"])  # noqa: E731
    assert [key(r) for r in a.records] == [key(r) for r in b.records if r["phase"] != "pretrain"]


def test_the_oracle_swings_up_at_the_centre_and_stays_safe():
    """The study planner with exact predictions: the known optimum (upright, centred) is reached
    and held, and the known unsafe set ([-10 deg, 225 deg] violated) is never entered."""
    torch.set_num_threads(1)
    spec = RunSpec(env="cartpole", method="oracle", seed=0, preset="study", overrides={"eval.grid_size": 3})
    cfg = resolve_config(spec)
    method = method_class("oracle")(cfg, make_task("cartpole"), torch.device("cpu"), 0)
    plan = next(p for p in build_schedule(cfg, "cartpole", 0, False) 
                if p.phase == "eval" and all(abs(v - 0.6) < 1e-9 for v in p.params.values()))
    rec = run_episode(CartPoleSwingUpEnv(), method, plan, None)
    assert rec["metrics"]["return"] > 150.0  # 181 measured; a pole that never comes up returns < 10
    assert rec["metrics"]["violation_rate"] == 0.0


def test_the_oracle_is_deterministic_and_resumes_exactly():
    spec = RunSpec(env="cartpole", method="oracle", seed=2, preset="smoke", overrides=TINY)
    a, b, store = ListSink(), ListSink(), MemoryCheckpointStore()
    run(spec, a, store)
    run(spec, b, MemoryCheckpointStore(), should_stop=lambda: False)  # the workers' path polls a stop check
    assert [r["metrics"]["return"] for r in a.records] == [r["metrics"]["return"] for r in b.records]
    resumed = MemoryCheckpointStore()
    resumed.blobs = {2: store.blobs[2]}
    c = ListSink()
    run(spec, c, resumed)
    assert [r["metrics"]["return"] for r in c.records] == [r["metrics"]["return"] for r in a.records[2:]]


def test_the_oracle_runs_on_the_cart_pole_only_and_reads_the_env_settings():
    with pytest.raises(ValueError, match="cartpole"):
        resolve_config(RunSpec(env="feeding", method="oracle"))
    cfg = resolve_config(RunSpec(env="cartpole", method="oracle", preset="smoke", overrides={"env.kwargs": {"force_mag": 15.0}}))
    m = method_class("oracle")(cfg, make_task("cartpole"), torch.device("cpu"), 0)
    assert m.dynamics.force_mag == 15.0 and m.dynamics.substeps == 10


# ---- lockstep evaluation on the true dynamics (method.lockstep) -----------------------------------

LOCKSTEP = {**TINY, "env.episode_steps": 25, "eval.grid_size": {"l": 2, "p_m": 2, "c_m": 1},
            "eval.lockstep": True, "method.lockstep": True}


def test_per_row_parameters_give_each_row_its_own_episode():
    """``for_cells``: rows in cell-major blocks per member, each integrated with its cell's parameters,
    bit for bit what that cell's rows give on their own; the torch path agrees to rounding."""
    cells = [{"l": 0.2, "p_m": 1.0, "c_m": 0.2}, {"l": 1.0, "p_m": 0.2, "c_m": 1.0}, {"l": 0.6, "p_m": 0.6, "c_m": 0.6}]
    states, _ = _random_rows(2 * 3 * 4, 5)  # 2 members x 3 cells x 4 rows
    s0 = torch.as_tensor(states).reshape(2, 12, 4)
    acts = torch.as_tensor(np.random.default_rng(6).uniform(-1.0, 1.0, size=(6, 2, 12, 1)))
    dyn = CartPoleDynamics(backend="cpu")
    together = dyn.for_cells(cells)(s0, acts)
    for b, params in enumerate(cells):
        dyn.set_params(params)
        rows = slice(4 * b, 4 * b + 4)
        alone = dyn.trajectory(s0[:, rows].contiguous(), acts[:, :, rows].contiguous())
        assert torch.equal(alone, together[:, :, rows]), b
    on_torch = CartPoleDynamics(backend="torch").for_cells(cells)(s0, acts)
    np.testing.assert_allclose(on_torch.numpy(), together.numpy(), rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="equal cell blocks"):
        dyn.for_cells(cells)(s0[:, :11], acts[:, :, :11])


def _oracle_plans(overrides, seed=4):
    spec = RunSpec(env="cartpole", method="oracle", seed=seed, preset="study", overrides=overrides)
    cfg = resolve_config(spec)
    plans = [p for p in build_schedule(cfg, "cartpole", seed, False) if p.phase == "eval"]
    return spec, cfg, plans


def test_an_oracle_cell_alone_gives_bit_for_bit_what_it_gives_in_the_batch():
    """No matmul decides the true dynamics' rows, so, unlike a learned model's lockstep (float order),
    a cell's episode is the same bits whatever cells run beside it and in whatever order."""
    from casrl.run import run_lockstep

    _, cfg, plans = _oracle_plans(LOCKSTEP)
    method = method_class("oracle")(cfg, make_task("cartpole", cfg.env.episode_steps), torch.device("cpu"), 4)
    envs = lambda n: [CartPoleSwingUpEnv(episode_steps=cfg.env.episode_steps) for _ in range(n)]  # noqa: E731
    together = run_lockstep(envs(len(plans)), method, plans, 4, None)
    alone = [run_lockstep(envs(1), method, [p], 4, None)[0] for p in plans]
    reordered = run_lockstep(envs(len(plans)), method, plans[::-1], 4, None)[::-1]
    key = lambda r: (r["cell"], r["metrics"]["return"], r["metrics"]["violation_rate"])  # noqa: E731
    assert [key(r) for r in alone] == [key(r) for r in together] == [key(r) for r in reordered]
    assert len({r["metrics"]["return"] for r in together}) == len(plans)  # the cells' episodes differ


def test_the_oracle_evaluates_in_lockstep_only_when_asked():
    """``eval.lockstep`` alone keeps the oracle's evaluation sequential (what its run key has always meant);
    ``method.lockstep`` plays it in lockstep, and the adaptive phase is the same either way."""
    plain, lock_only, both = ListSink(), ListSink(), ListSink()
    base = {k: v for k, v in LOCKSTEP.items() if k not in ("eval.lockstep", "method.lockstep")}
    for sink, extra in ((plain, {}), (lock_only, {"eval.lockstep": True}), (both, LOCKSTEP)):
        run(RunSpec(env="cartpole", method="oracle", seed=4, preset="study", overrides={**base, **extra}),
            sink, MemoryCheckpointStore())
    ret = lambda s, phase: [r["metrics"]["return"] for r in s.records if r["phase"] == phase]  # noqa: E731
    assert ret(lock_only, "adapt") == ret(plain, "adapt") == ret(both, "adapt")
    assert ret(lock_only, "eval") == ret(plain, "eval")
    assert ret(both, "eval") != ret(plain, "eval")  # each cell's own stream, not the method's
    # stopped inside the lockstep group, then resumed: the group is played again, the same bits
    from casrl.run import RunStopped

    sink, store, polls = ListSink(), MemoryCheckpointStore(), {"n": 0}
    n_adapt = len(ret(both, "adapt"))

    def should_stop() -> bool:
        polls["n"] += len(sink.records) >= n_adapt
        return polls["n"] > 10  # a few control steps into the group (polled once per step, and throttled inside)

    spec = RunSpec(env="cartpole", method="oracle", seed=4, preset="study", overrides={**base, **LOCKSTEP})
    with pytest.raises(RunStopped):
        run(spec, sink, store, should_stop=should_stop)
    assert len(sink.records) == n_adapt
    run(spec, sink, store)
    assert ret(sink, "eval") == ret(both, "eval")
    assert [r["cell"] for r in both.records if r["phase"] == "eval"] == [r["cell"] for r in plain.records if r["phase"] == "eval"]
    with pytest.raises(ValueError, match="true_reward"):
        resolve_config(RunSpec(env="cartpole", method="oracle", preset="smoke",
                               overrides={**LOCKSTEP, "method.true_reward": True}))
