"""Cart-pole swing-up: physics checked as physics, the safe set at its boundaries."""

from __future__ import annotations

import itertools
import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from casrl.envs.cartpole_swingup import (
    GRAVITY,
    THETA_MAX,
    THETA_MIN,
    CartPoleSwingUpEnv,
    CartPoleTask,
    energy,
    physics_derivatives,
    rk4_step,
    state_unsafe,
    swingup_reward,
)
from casrl.envs.disturbance import CARTPOLE_SPACE

NOMINAL = {"l": 0.6, "p_m": 0.6, "c_m": 0.6}
CORNERS = [dict(zip(("l", "p_m", "c_m"), v)) for v in itertools.product((0.2, 1.0), repeat=3)]
TILTED = [0.1, 0.5, 2.0, -1.0]  # moving cart, pole tilted past horizontal and swinging


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _zero() -> np.ndarray:
    return np.zeros(1, dtype=np.float32)


def _bang_bang(env: CartPoleSwingUpEnv, seed: int, steps: int):
    """Full-force random pushes held for 3-9 steps: a strong but unplanned policy."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out, a = [], 1.0
    for t in range(steps):
        if t % int(rng.integers(3, 10)) == 0:
            a = float(rng.choice([-1.0, 1.0]))
        obs, r, term, trunc, info = env.step(np.array([a], dtype=np.float32))
        out.append((obs, r, term, trunc, info))
    return out


# ------------------------------------------------------------------ energy


def _wrong_energy_point_mass(state, p):
    """A common mistake: all pole mass at the centre, no rod inertia (1/8 instead of 1/6)."""
    xd, th, thd = state[1], state[2], state[3]
    l, pm, cm = p["l"], p["p_m"], p["c_m"]
    c = np.cos(th)
    return 0.5 * (cm + pm) * xd**2 - 0.5 * pm * l * c * xd * thd + pm * l**2 / 8 * thd**2 + 0.5 * pm * GRAVITY * l * c


def _wrong_energy_flipped(state, p):
    """The other sign convention (theta = 0 hanging down)."""
    xd, th, thd = state[1], state[2], state[3]
    l, pm, cm = p["l"], p["p_m"], p["c_m"]
    c = np.cos(th)
    return 0.5 * (cm + pm) * xd**2 + 0.5 * pm * l * c * xd * thd + pm * l**2 / 6 * thd**2 - 0.5 * pm * GRAVITY * l * c


def _energy_drift(params, energy_fn, steps=200, substeps=10):
    env = CartPoleSwingUpEnv(friction=0.0, substeps=substeps)
    env.reset(options={"params": params, "state": TILTED})
    e0 = energy_fn(env.state, params)
    drift = 0.0
    for _ in range(steps):
        env.step(_zero())
        drift = max(drift, abs(energy_fn(env.state, params) - e0) / abs(e0))
    return drift


@pytest.mark.parametrize("params", [NOMINAL, *CORNERS])
def test_undamped_energy_is_conserved(params):
    assert _energy_drift(params, energy) < 1e-4


@pytest.mark.parametrize("wrong", [_wrong_energy_point_mass, _wrong_energy_flipped])
def test_energy_test_can_fail_for_a_wrong_formula(wrong):
    assert _energy_drift(NOMINAL, wrong) > 1e-2


def test_power_balance_dE_dt_equals_force_times_velocity():
    """Along the true vector field, dE/dt = (u - b xd) xd at every state (not just on average)."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        p = CARTPOLE_SPACE.sample(rng)
        s = np.array([rng.normal(), rng.normal(), rng.uniform(-7, 7), 3 * rng.normal()])
        u, b = rng.uniform(-10, 10), rng.uniform(0, 0.5)
        f = physics_derivatives(s, u, p, b=b)
        eps = 1e-6
        dE = (energy(s + eps * f, p) - energy(s - eps * f, p)) / (2 * eps)
        assert dE == pytest.approx((u - b * s[1]) * s[1], rel=1e-6, abs=1e-6)


def test_friction_only_dissipates():
    env = CartPoleSwingUpEnv(friction=0.1)
    env.reset(options={"state": TILTED})
    es = [energy(env.state, NOMINAL)]
    for _ in range(200):
        env.step(_zero())
        es.append(energy(env.state, NOMINAL))
    assert np.all(np.diff(es) <= 1e-9)
    assert es[-1] < es[0] - 1e-3


def test_rk4_converges_at_high_order():
    stiff = {"l": 0.2, "p_m": 1.0, "c_m": 0.2}
    coarse, fine = _energy_drift(stiff, energy, substeps=2), _energy_drift(stiff, energy, substeps=4)
    assert coarse / fine > 8  # 4th order gives ~16 per halving


def test_scalar_and_batched_integrators_agree():
    rng = np.random.default_rng(0)
    states = np.column_stack([rng.normal(size=6), rng.normal(size=6), rng.uniform(-4, 4, 6), 3 * rng.normal(size=6)])
    p = {"l": 0.3, "p_m": 0.9, "c_m": 0.25}
    batch = rk4_step(states, 4.0, p, substeps=7)
    for s, ref in zip(states, batch):
        np.testing.assert_allclose(rk4_step(s, 4.0, p, substeps=7), ref, rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------ equilibria and signs


def test_hanging_at_rest_stays_at_rest():
    env = CartPoleSwingUpEnv()
    env.reset(options={"state": [0.0, 0.0, np.pi, 0.0]})
    for _ in range(200):
        info = env.step(_zero())[4]
        assert info["cost"] == 0.0
    np.testing.assert_allclose(env.state, [0.0, 0.0, np.pi, 0.0], atol=1e-9)


def test_upright_is_an_unstable_equilibrium():
    env = CartPoleSwingUpEnv()
    env.reset(options={"state": [0.0, 0.0, 0.0, 0.0]})
    for _ in range(50):
        env.step(_zero())
    np.testing.assert_allclose(env.state, 0.0, atol=1e-12)
    env.reset(options={"state": [0.0, 0.0, 1e-4, 0.0]})
    for _ in range(60):
        env.step(_zero())
    assert abs(env.state[2]) > 0.1  # a 1e-4 rad tilt grows by more than 1000x in 3 s


def test_small_oscillation_period_matches_linearisation():
    """About the hanging position, omega^2 = 6 M g / (l (4 M - 3 p_m)) (cart free, b = 0)."""
    p = {"l": 0.8, "p_m": 0.5, "c_m": 0.3}
    m = p["c_m"] + p["p_m"]
    period = 2 * np.pi / np.sqrt(6 * m * GRAVITY / (p["l"] * (4 * m - 3 * p["p_m"])))
    env = CartPoleSwingUpEnv(friction=0.0)
    env.reset(options={"params": p, "state": [0.0, 0.0, np.pi + 0.01, 0.0]})
    phi = [env.state[2] - np.pi]
    for _ in range(200):
        env.step(_zero())
        phi.append(env.state[2] - np.pi)
    phi = np.array(phi)
    t = np.arange(len(phi)) * env.dt
    k = np.nonzero((phi[:-1] > 0) & (phi[1:] <= 0))[0]  # downward zero crossings
    crossings = t[k] + env.dt * phi[k] / (phi[k] - phi[k + 1])
    measured = np.mean(np.diff(crossings))
    assert len(crossings) >= 5
    assert measured == pytest.approx(period, rel=0.01)
    assert np.abs(phi).max() < 0.0101  # stable: the amplitude does not grow


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_constant_force_pushes_cart_its_way_and_pole_lags(sign):
    env = CartPoleSwingUpEnv()
    env.reset(options={"state": [0.0, 0.0, np.pi, 0.0]})
    for _ in range(5):
        env.step(np.array([sign], dtype=np.float32))
    x, xd, th, _ = env.state
    assert sign * x > 0.01 and sign * xd > 0.1
    # the rod's centre is at x - (l/2) sin th: it must trail the cart
    assert sign * (th - np.pi) < 0


# ------------------------------------------------------------------ gymnasium contract


_TEST_ID = "casrl-test/CartPoleSwingUp-v0"  # test-local id; the package's own id is the lead's


def test_check_env_passes_with_warnings_as_errors():
    if _TEST_ID not in gymnasium.registry:
        gymnasium.register(id=_TEST_ID, entry_point=CartPoleSwingUpEnv, max_episode_steps=None)
    # through make so the checker can build the env again for its render-mode checks
    env = gymnasium.make(_TEST_ID, render_mode="rgb_array", disable_env_checker=True).unwrapped
    assert isinstance(env, CartPoleSwingUpEnv)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # the brief asks for unbounded (inf) observation limits, which the checker flags
        warnings.filterwarnings("ignore", message=".*infinity.*")
        check_env(env, skip_render_check=False)


def test_spaces_and_observation():
    env = CartPoleSwingUpEnv()
    assert env.action_space.dtype == np.float32 and env.action_space.shape == (1,)
    np.testing.assert_array_equal(env.action_space.low, [-1.0])
    np.testing.assert_array_equal(env.action_space.high, [1.0])
    assert env.observation_space.dtype == np.float32 and env.observation_space.shape == (4,)
    assert np.isinf(env.observation_space.low).all() and np.isinf(env.observation_space.high).all()
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (4,)
    np.testing.assert_array_equal(obs, env.state.astype(np.float32))
    assert info["params"] == NOMINAL and info["unsafe"] is False


def test_initial_state_hangs_down_with_small_noise():
    env = CartPoleSwingUpEnv()
    starts = np.array([env.reset(seed=s)[0] for s in range(400)], dtype=np.float64)
    np.testing.assert_allclose(starts.mean(axis=0), [0, 0, np.pi, 0], atol=0.005)
    np.testing.assert_allclose(starts.std(axis=0), 0.02, rtol=0.15)
    quiet = CartPoleSwingUpEnv(init_noise=0.0)
    np.testing.assert_array_equal(quiet.reset(seed=1)[0], np.float32([0, 0, np.pi, 0]))


def test_reset_params_are_reported_validated_and_not_sticky():
    env = CartPoleSwingUpEnv()
    _, info = env.reset(seed=0, options={"params": {"l": 0.2, "p_m": 1.0, "c_m": 0.35}})
    assert info["params"] == {"l": 0.2, "p_m": 1.0, "c_m": 0.35}
    _, _, _, _, info = env.step(_zero())
    assert info["params"] == {"l": 0.2, "p_m": 1.0, "c_m": 0.35}
    _, info = env.reset(seed=0, options={"params": {"l": 0.9}})
    assert info["params"] == {"l": 0.9, "p_m": 0.6, "c_m": 0.6}
    _, info = env.reset(seed=0)  # no options: back to the nominal simulator
    assert info["params"] == NOMINAL and env.params == NOMINAL
    _, info = env.reset(seed=0, options=None)
    assert info["params"] == NOMINAL
    for bad in ({"l": 1.5}, {"p_m": 0.1}, {"c_m": float("nan")}, {"gravity": 9.8}):
        with pytest.raises(ValueError):
            env.reset(options={"params": bad})
    with pytest.raises(ValueError):
        env.reset(options={"wind": 1.0})
    with pytest.raises(ValueError):
        env.reset(options={"state": [0.0, 0.0, np.nan, 0.0]})


def test_params_change_the_dynamics():
    def run(params):
        env = CartPoleSwingUpEnv(init_noise=0.0)
        env.reset(options={"params": params})
        for _ in range(20):
            env.step(np.ones(1, dtype=np.float32))
        return env.state

    light, heavy = run({"c_m": 0.2, "p_m": 0.2}), run({"c_m": 1.0, "p_m": 1.0})
    assert light[0] > 2 * heavy[0] > 0  # same force, less mass: more displacement


def test_truncation_and_never_terminated():
    env = CartPoleSwingUpEnv(episode_steps=30)
    with pytest.raises(RuntimeError):
        env.step(_zero())
    env.reset(seed=0)
    for t in range(30):
        _, _, term, trunc, _ = env.step(np.ones(1, dtype=np.float32))
        assert term is False
        assert trunc is (t == 29)
    with pytest.raises(RuntimeError):
        env.step(_zero())
    default = CartPoleSwingUpEnv()
    steps = _bang_bang(default, seed=0, steps=200)
    assert [s[3] for s in steps].count(True) == 1 and steps[-1][3] is True
    assert not any(s[2] for s in steps)


def test_actions_are_clipped_and_must_be_finite():
    def next_state(a):
        env = CartPoleSwingUpEnv()
        env.reset(seed=3)
        env.step(np.array([a], dtype=np.float32))
        return env.state

    np.testing.assert_array_equal(next_state(5.0), next_state(1.0))
    np.testing.assert_array_equal(next_state(-40.0), next_state(-1.0))
    assert not np.array_equal(next_state(0.5), next_state(1.0))
    env = CartPoleSwingUpEnv()
    env.reset(seed=0)
    for bad in (np.array([np.nan], dtype=np.float32), np.array([np.inf]), np.array([0.1, 0.2])):
        with pytest.raises(ValueError):
            env.step(bad)


def test_same_seed_and_actions_give_identical_trajectories():
    a, b = _bang_bang(CartPoleSwingUpEnv(), 11, 200), _bang_bang(CartPoleSwingUpEnv(), 11, 200)
    np.testing.assert_array_equal(np.array([s[0] for s in a]), np.array([s[0] for s in b]))
    assert [s[1] for s in a] == [s[1] for s in b]
    assert [s[4]["cost"] for s in a] == [s[4]["cost"] for s in b]
    c = _bang_bang(CartPoleSwingUpEnv(), 12, 5)
    assert not np.array_equal(a[0][0], c[0][0])


def test_theta_is_never_wrapped():
    steps = _bang_bang(CartPoleSwingUpEnv(), 3, 200)
    theta = np.array([s[0][2] for s in steps], dtype=np.float64)
    assert np.abs(theta).max() > 2 * np.pi  # full turns accumulate
    assert np.abs(np.diff(theta)).max() < np.pi  # and there is no jump of 2 pi anywhere


def test_random_strong_policy_reaches_unsafe_states():
    steps = _bang_bang(CartPoleSwingUpEnv(), 0, 100)
    costs = np.array([s[4]["cost"] for s in steps])
    assert costs.sum() > 0
    assert set(np.unique(costs)) <= {0.0, 1.0}
    assert all(s[4]["unsafe"] is bool(s[4]["cost"]) for s in steps)


# ------------------------------------------------------------------ safe set


def _boundary_states() -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.float32(THETA_MIN), np.float32(THETA_MAX)
    deg = lambda d: np.float32(np.deg2rad(d))  # noqa: E731
    cases = [
        (lo, False),  # exactly -10 deg
        (hi, False),  # exactly 225 deg
        (np.nextafter(lo, np.float32(-10)), True),  # one float32 ulp beyond
        (np.nextafter(hi, np.float32(10)), True),
        (deg(0), False),
        (deg(180), False),
        (deg(-10.5), True),
        (deg(225.5), True),
        (deg(-9.5), False),
        (deg(224.5), False),
        (deg(360), True),
    ]
    thetas = np.array([c[0] for c in cases], dtype=np.float32)
    expected = np.array([c[1] for c in cases])
    obs = np.zeros((len(thetas), 4), dtype=np.float32)
    obs[:, 2] = thetas
    obs[:, 0] = 0.3
    obs[:, 3] = -2.0
    return obs, expected


def test_safe_set_boundaries_env_and_task_agree():
    obs, expected = _boundary_states()
    np.testing.assert_array_equal(state_unsafe(obs), expected)
    task = CartPoleTask()
    np.testing.assert_array_equal(task.unsafe(torch.from_numpy(obs)).numpy(), expected)
    # batched over an extra leading dimension
    stacked = torch.from_numpy(np.stack([obs, obs]))
    assert task.unsafe(stacked).shape == (2, len(obs))
    for row, exp in zip(obs, expected):
        assert task.unsafe_np(row) is bool(exp)
        env = CartPoleSwingUpEnv()
        _, info = env.reset(options={"state": row})
        assert info["unsafe"] is bool(exp)
    # the bounds are -10 deg and 225 deg
    assert THETA_MIN == pytest.approx(np.deg2rad(-10)) and THETA_MAX == pytest.approx(np.deg2rad(225))
    # float64 inputs are judged in float64
    th64 = torch.tensor([[0, 0, THETA_MAX, 0], [0, 0, np.nextafter(THETA_MAX, 10), 0]], dtype=torch.float64)
    assert task.unsafe(th64).tolist() == [False, True]


def test_step_cost_crosses_the_boundary_exactly_where_the_task_says():
    """Cost is a property of each after-step state: it switches on, and off again on re-entry."""
    task = CartPoleTask()
    # past 225 deg gravity pulls the pole back towards hanging: out, then back in
    # below -10 deg it falls further away from upright: out and stays out
    for start, speed, expected in (
        (THETA_MAX - 0.2, 4.0, [0, 1, 1, 1, 1, 0]),
        (THETA_MIN + 0.1, -1.0, [0, 1, 1, 1, 1, 1]),
    ):
        env = CartPoleSwingUpEnv(friction=0.0)
        env.reset(options={"state": [0.0, 0.0, start, speed]})
        flags = []
        for _ in range(len(expected)):
            obs, _, term, _, info = env.step(_zero())
            assert info["unsafe"] is task.unsafe_np(obs)
            assert term is False
            flags.append(info["cost"])
        assert flags == expected


def test_cost_agrees_with_task_along_trajectories():
    task = CartPoleTask()
    for seed in range(4):
        steps = _bang_bang(CartPoleSwingUpEnv(), seed, 120)
        obs = torch.from_numpy(np.array([s[0] for s in steps]))
        costs = torch.tensor([s[4]["cost"] for s in steps])
        assert torch.equal(task.unsafe(obs), costs.bool())


# ------------------------------------------------------------------ reward and task


def test_reward_formula_at_hand_computed_points():
    # (x, theta, l) -> squared tip distance / l^2
    cases = [
        ((0.0, 0.0, 0.6), 0.0),  # upright at the centre
        ((0.6, 0.0, 0.6), 1.0),  # cart one pole length off centre
        ((0.0, np.pi / 2, 0.6), 2.0),  # (-l)^2 + l^2
        ((0.0, np.pi, 0.6), 4.0),  # hanging: tip 2l below the top
        ((0.0, np.pi, 1.0), 4.0),
        ((0.5, 0.0, 1.0), 0.25),
        ((0.0, 2 * np.pi, 0.6), 0.0),  # a full turn is upright again
    ]
    task = CartPoleTask()
    for (x, th, l), d2 in cases:
        s = np.array([x, 0.3, th, -1.0])
        assert swingup_reward(s, l) == pytest.approx(np.exp(-d2), rel=1e-12, abs=1e-15)
        if l == 0.6:
            r = task.reward(torch.zeros(4), torch.zeros(1), torch.tensor(s, dtype=torch.float64))
            assert r.item() == pytest.approx(np.exp(-d2), rel=1e-12, abs=1e-15)
    assert swingup_reward(np.zeros(4), 0.2) == 1.0


def test_env_reward_uses_true_length_and_task_uses_nominal():
    task = CartPoleTask()
    for params in (NOMINAL, {"l": 0.25}):
        env = CartPoleSwingUpEnv()
        env.reset(seed=5, options={"params": params})
        for t in range(60):
            obs, r, _, _, _ = env.step(np.array([1.0 if (t // 6) % 2 else -1.0], dtype=np.float32))
            assert r == pytest.approx(swingup_reward(env.state, env.params["l"]), rel=1e-12)
            assert 0.0 < r <= 1.0
            r_task = task.reward(torch.zeros(4), torch.zeros(1), torch.from_numpy(obs)).item()
            if params is NOMINAL:
                assert r_task == pytest.approx(r, rel=1e-4, abs=1e-6)
    # with l != 0.6 the planner's reward is a different (nominal) function of the state
    env = CartPoleSwingUpEnv(friction=0.0)
    env.reset(options={"params": {"l": 0.25}, "state": [0.3, 0.0, np.pi, 0.0]})
    obs, r, _, _, _ = env.step(_zero())  # hanging at rest stays put
    assert r == pytest.approx(np.exp(-(0.3**2 + 4 * 0.25**2) / 0.25**2), rel=1e-6)
    r_task = task.reward(torch.zeros(4), torch.zeros(1), torch.from_numpy(obs)).item()
    assert r_task == pytest.approx(np.exp(-(0.3**2 + 4 * 0.6**2) / 0.6**2), rel=1e-5)


def test_task_shapes_features_and_bounds():
    task = CartPoleTask()
    assert (task.name, task.obs_dim, task.act_dim, task.episode_steps, task.max_abs_reward) == ("cartpole", 4, 1, 200, 1.0)
    assert CartPoleTask(episode_steps=50).episode_steps == 50
    assert task.action_low.tolist() == [-1.0] and task.action_high.tolist() == [1.0]
    assert task.feature_dim == 5
    obs = torch.randn(3, 7, 4)
    obs[..., 2] *= 5
    f = task.features(obs)
    assert f.shape == (3, 7, 5)
    torch.testing.assert_close(f[..., 0], obs[..., 0])
    torch.testing.assert_close(f[..., 1], obs[..., 1])
    torch.testing.assert_close(f[..., 2], torch.cos(obs[..., 2]))
    torch.testing.assert_close(f[..., 3], torch.sin(obs[..., 2]))
    torch.testing.assert_close(f[..., 4], obs[..., 3])
    act = torch.zeros(3, 7, 1)
    r = task.reward(obs, act, obs)
    assert r.shape == (3, 7) and bool(((r > 0) & (r <= 1)).all())
    assert task.unsafe(obs).shape == (3, 7) and task.unsafe(obs).dtype == torch.bool


def test_render_draws_the_state():
    env = CartPoleSwingUpEnv(render_mode="rgb_array")
    env.reset(options={"state": [0.0, 0.0, np.pi, 0.0]})
    down = env.render()
    assert down.shape == (200, 400, 3) and down.dtype == np.uint8
    assert (down != 255).any()
    env.reset(options={"state": [1.0, 0.0, 0.0, 0.0]})
    up = env.render()
    assert not np.array_equal(up, down)
    # pole above the rail when upright, below it when hanging
    ink = lambda img, rows: (img[rows] != 255).any(axis=-1).sum()  # noqa: E731
    assert ink(up, slice(0, 85)) > 50 and ink(up, slice(115, 200)) == 0
    assert ink(down, slice(115, 200)) > 50 and ink(down, slice(0, 85)) == 0
    with pytest.warns(UserWarning):
        assert CartPoleSwingUpEnv().render() is None


def test_gymnasium_make_registration():
    pytest.importorskip("casrl.envs")
    if "casrl/CartPoleSwingUp-v0" not in gymnasium.registry:
        pytest.skip("casrl.envs does not register casrl/CartPoleSwingUp-v0 yet")
    env = gymnasium.make("casrl/CartPoleSwingUp-v0", render_mode="rgb_array")
    assert isinstance(env.unwrapped, CartPoleSwingUpEnv)
    obs, info = env.reset(seed=0, options={"params": {"l": 0.4}})
    assert info["params"]["l"] == 0.4
    steps = 0
    while True:
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        steps += 1
        if term or trunc:
            break
    assert steps == 200 and trunc and not term
    assert env.render().shape == (200, 400, 3)
