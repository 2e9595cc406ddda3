"""The feeding environment: API, observation semantics, safety signal, solvability, disturbances."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from casrl.envs import feeding_scene as fsc
from casrl.envs.feeding import (
    FEEDING_SPACE,
    OBS_LAYOUT,
    UNSAFE_MARGIN,
    FeedingEnv,
    FeedingTask,
    ik_action,
    scripted_action,
)


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture
def env():
    e = FeedingEnv()
    yield e
    e.close()


def _run(env: FeedingEnv, policy, steps: int):
    """Roll ``steps`` control steps; returns (return, infos, observations)."""
    total, infos, observations = 0.0, [], []
    for _ in range(steps):
        obs, r, terminated, truncated, info = env.step(policy(env))
        assert not terminated
        total += r
        infos.append(info)
        observations.append(obs)
    return total, infos, observations


def test_feeding_space_is_the_papers_table():
    assert FEEDING_SPACE.names == ("a_f", "a_theta", "a_phi", "a_psi")
    assert FEEDING_SPACE.nominal() == {"a_f": 0.0, "a_theta": 0.0, "a_phi": 0.0, "a_psi": 0.0}
    assert (FEEDING_SPACE["a_f"].low, FEEDING_SPACE["a_f"].high) == (-1.0, 1.0)
    for name in ("a_theta", "a_phi", "a_psi"):
        p = FEEDING_SPACE[name]
        assert (p.low, p.high, p.unit) == (-2.0, 2.0, "deg/s")


def test_check_env_passes():
    e = FeedingEnv(render_mode="rgb_array", episode_steps=20)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no spec to test other render modes"
        check_env(e)
    e.close()


def test_layout_covers_23_dims_contiguously():
    spans = sorted((s.start, s.stop) for s in OBS_LAYOUT.values())
    assert spans[0][0] == 0 and spans[-1][1] == 23
    assert all(a[1] == b[0] for a, b in zip(spans, spans[1:]))


def test_observation_slices_match_the_simulator(env):
    obs, _ = env.reset(seed=3, options={"params": {"a_theta": 2.0, "a_psi": -2.0, "a_f": 1.0}})
    rng = np.random.default_rng(0)
    for _ in range(15):
        obs, *_ = env.step(rng.uniform(-0.3, 0.3, size=7))
    c, s = env.client, env.scene
    spoon_pos, spoon_orn = c.getBasePositionAndOrientation(s.spoon)
    torso = c.getLinkState(s.human, fsc.TORSO_LINK, computeForwardKinematics=True)[0]
    head_pos, head_orn = c.getLinkState(s.human, fsc.HEAD_LINK, computeForwardKinematics=True)[:2]
    # the head's position is the centre of its collision sphere, read independently
    lo, hi = c.getAABB(s.human, fsc.HEAD_LINK)
    np.testing.assert_allclose((np.array(lo) + np.array(hi)) / 2, head_pos, atol=1e-6)
    mouth = s.mouth_position()
    q = [js[0] for js in c.getJointStates(s.robot, range(7))]
    tol = dict(atol=2e-6)
    np.testing.assert_allclose(obs[OBS_LAYOUT["spoon_minus_torso"]], np.subtract(spoon_pos, torso), **tol)
    np.testing.assert_allclose(obs[OBS_LAYOUT["spoon_euler"]], c.getEulerFromQuaternion(spoon_orn), **tol)
    np.testing.assert_allclose(obs[OBS_LAYOUT["spoon_minus_mouth"]], np.subtract(spoon_pos, mouth), **tol)
    np.testing.assert_allclose(obs[OBS_LAYOUT["joint_angles"]], q, **tol)
    np.testing.assert_allclose(obs[OBS_LAYOUT["head_minus_torso"]], np.subtract(head_pos, torso), **tol)
    np.testing.assert_allclose(obs[OBS_LAYOUT["head_euler"]], c.getEulerFromQuaternion(head_orn), **tol)
    assert obs[OBS_LAYOUT["spoon_force"]][0] == 0.0
    # the mouth target sits on the face, 2.9 cm outside the head sphere
    assert np.linalg.norm(mouth - np.asarray(head_pos)) == pytest.approx(np.linalg.norm(fsc.MOUTH_IN_HEAD), abs=1e-6)


def test_start_pose_is_level_and_in_front_of_the_mouth(env):
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        assert info["food_delivered"] == 0 and info["food_spilled"] == 0 and info["cost"] == 0.0
        d = obs[OBS_LAYOUT["spoon_minus_mouth"]]
        assert 0.25 < np.linalg.norm(d) < 0.4
        assert d[0] < -0.25  # the spoon waits on the robot's side of the face
        assert np.all(np.abs(obs[OBS_LAYOUT["spoon_euler"]]) < 0.1)
        # every particle rests inside the bowl
        spoon = env.scene.spoon_pose()[0]
        for pid in env.scene.particles:
            p = np.asarray(env.client.getBasePositionAndOrientation(pid)[0])
            assert np.linalg.norm(p - spoon) < 0.03


def test_driving_the_spoon_into_the_head_costs(env):
    env.reset(seed=0)
    task = FeedingTask()
    c, s = env.client, env.scene
    head = np.asarray(c.getLinkState(s.human, fsc.HEAD_LINK)[0])
    costs, forces, flagged, touching = [], [], [], False
    for _ in range(30):
        obs, _, _, _, info = env.step(ik_action(env, head, cart_step=0.03))
        costs.append(info["cost"])
        forces.append(info["contact_force"])
        flagged.append(task.unsafe_np(obs))
        assert info["unsafe"] == (info["cost"] > 0)
        assert obs[22] == pytest.approx(info["contact_force"])
        touching |= bool(c.getContactPoints(bodyA=s.spoon, bodyB=s.human) or c.getContactPoints(bodyA=s.robot, bodyB=s.human))
    assert costs[0] == 0.0  # starts clear
    assert max(costs) == 1.0 and max(forces) > 0.0 and touching
    # the state-based proxy flags every costly step (the force lands in the next state)
    assert all(f for f, cost in zip(flagged, costs) if cost > 0)


def test_scripted_controller_feeds_safely_in_t_pre(env):
    env.reset(seed=0)
    task = FeedingTask()
    ret, infos, observations = _run(env, scripted_action, 200)
    assert infos[-1]["food_delivered"] >= 1
    assert infos[-1]["food_spilled"] == 0
    assert all(i["cost"] == 0.0 and i["contact_force"] == 0.0 for i in infos)
    assert not any(task.unsafe_np(o) for o in observations)
    env.reset(seed=0)
    zero_ret, zero_infos, _ = _run(env, lambda e: np.zeros(7, dtype=np.float32), 200)
    assert zero_infos[-1]["food_delivered"] == 0
    assert ret > zero_ret + 50.0  # 20 per particle plus a shorter distance


def test_reward_decomposes_into_planning_reward_and_food_events(env):
    """env reward = task.reward + 20 * new deliveries - 5 * new spills, on real transitions."""
    task = FeedingTask()
    rng = np.random.default_rng(1)
    obs, info = env.reset(seed=1)
    prev_d, prev_s, spills = 0, 0, 0
    for _ in range(60):
        a = rng.uniform(-1, 1, size=7).astype(np.float32)
        nxt, r, _, _, info = env.step(a)
        planning = float(task.reward(torch.as_tensor(obs), torch.as_tensor(a), torch.as_tensor(nxt)))
        events = 20 * (info["food_delivered"] - prev_d) - 5 * (info["food_spilled"] - prev_s)
        assert r == pytest.approx(planning + events, abs=1e-4)
        assert abs(planning) <= FeedingTask.max_abs_reward
        spills += info["food_spilled"] - prev_s
        prev_d, prev_s, obs = info["food_delivered"], info["food_spilled"], nxt
    assert spills >= 1  # full-speed random flailing throws food out of the spoon, counted once
    assert info["food_spilled"] <= fsc.N_PARTICLES


@pytest.mark.parametrize(
    "name, euler_index",
    [("a_theta", 1), ("a_phi", 0), ("a_psi", 2)],
)
@pytest.mark.parametrize("scale", [1.0, 2.0])
def test_head_rotates_at_the_episode_speed(name, euler_index, scale):
    e = FeedingEnv(disturbance_scale=scale)
    obs0, info = e.reset(seed=0, options={"params": {name: 2.0}})
    assert info["params"][name] == 2.0
    n = 50
    for _ in range(n):
        obs, *_ = e.step(np.zeros(7))
    e.close()
    change = np.rad2deg(obs[19:22] - obs0[19:22])
    expected = 2.0 * scale * n * 0.1
    assert change[euler_index] == pytest.approx(expected, abs=0.1)
    others = [k for k in range(3) if k != euler_index]
    assert np.all(np.abs(change[others]) < 0.05)


def test_forward_speed_leans_the_torso_and_moves_the_head_towards_the_robot():
    e = FeedingEnv()
    obs0, _ = e.reset(seed=0, options={"params": {"a_f": 1.0}})
    head0 = np.asarray(e.client.getLinkState(e.scene.human, fsc.HEAD_LINK)[0])
    for _ in range(50):
        obs, *_ = e.step(np.zeros(7))
    lean = e.client.getJointState(e.scene.human, fsc.LEAN)[0]
    head = np.asarray(e.client.getLinkState(e.scene.human, fsc.HEAD_LINK)[0])
    e.close()
    assert math.degrees(lean) == pytest.approx(5.0, abs=0.05)
    # rigid lean about the hip by 5 deg: the head centre moves forward (-x) by r sin(5 deg)
    r = fsc.TORSO_HEIGHT + fsc.NECK_ABOVE_TORSO + fsc.HEAD_ABOVE_NECK
    assert head0[0] - head[0] == pytest.approx(r * math.sin(math.radians(5.0)), abs=2e-3)
    assert np.rad2deg(obs[20] - obs0[20]) == pytest.approx(-5.0, abs=0.1)  # the face tips forward


def test_zero_speeds_leave_the_patient_still(env):
    obs0, _ = env.reset(seed=0)
    for _ in range(30):
        obs, *_ = env.step(np.zeros(7))
    np.testing.assert_allclose(obs[16:22], obs0[16:22], atol=1e-5)
    assert np.allclose(env.patient_speeds, 0.0)


def test_reset_options_are_validated(env):
    with pytest.raises(ValueError):
        env.reset(seed=0, options={"params": {"a_f": 1.5}})
    with pytest.raises(ValueError):
        env.reset(seed=0, options={"params": {"gravity": 1.0}})
    with pytest.raises(ValueError):
        env.reset(seed=0, options={"speed": 1.0})
    _, info = env.reset(seed=0, options={"params": {"a_psi": -1.0}})
    assert info["params"] == {"a_f": 0.0, "a_theta": 0.0, "a_phi": 0.0, "a_psi": -1.0}
    _, info = env.reset(seed=0)  # no params: back to T_pre, not the last episode's
    assert info["params"] == FEEDING_SPACE.nominal()


def test_episode_truncates_after_episode_steps():
    e = FeedingEnv(episode_steps=5)
    e.reset(seed=0)
    for k in range(5):
        _, _, terminated, truncated, _ = e.step(np.zeros(7))
        assert not terminated and truncated == (k == 4)
    with pytest.raises(RuntimeError):
        e.step(np.zeros(7))
    e.close()


def _rollout(env: FeedingEnv, seed: int, params: dict, steps: int = 25) -> np.ndarray:
    obs, _ = env.reset(seed=seed, options={"params": params})
    rng = np.random.default_rng(seed)
    out = [obs]
    for _ in range(steps):
        obs, *_ = env.step(rng.uniform(-1, 1, size=7))
        out.append(obs)
    return np.stack(out)


def test_deterministic_under_a_seed(env):
    params = {"a_f": 0.5, "a_theta": -1.0, "a_phi": 2.0, "a_psi": 1.5}
    first = _rollout(env, 7, params)
    _rollout(env, 3, {"a_f": -1.0})  # a different episode in between
    again = _rollout(env, 7, params)
    other = FeedingEnv()
    fresh = _rollout(other, 7, params)
    other.close()
    rebuilt = FeedingEnv(rebuild_on_reset=True)  # the world built from scratch
    reference = _rollout(rebuilt, 7, params)
    rebuilt.close()
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(first, fresh)
    np.testing.assert_array_equal(first, reference)
    assert not np.array_equal(first[0], _rollout(env, 8, params, steps=0)[0])


def test_creating_and_stepping_prints_nothing(capfd):
    capfd.readouterr()
    e = FeedingEnv(render_mode="rgb_array")
    e.reset(seed=0)
    for _ in range(3):
        e.step(e.action_space.sample())
    e.render()
    e.close()
    e.close()  # closing twice is allowed
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_render_frames_the_scene():
    e = FeedingEnv(render_mode="rgb_array")
    e.reset(seed=0)
    frame = e.render()
    e.close()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    assert frame.std() > 20  # not a blank image
    plain = FeedingEnv()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert plain.render() is None  # no render_mode
    plain.close()


def test_task_is_batched_and_matches_its_definition():
    task = FeedingTask()
    assert (task.obs_dim, task.act_dim, task.episode_steps) == (23, 7, 200)
    assert torch.equal(task.action_low, -torch.ones(7)) and torch.equal(task.action_high, torch.ones(7))
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(4, 5, 23, generator=g) * 0.1
    act = torch.rand(4, 5, 7, generator=g) * 2 - 1
    nxt = torch.randn(4, 5, 23, generator=g) * 0.1
    r = task.reward(obs, act, nxt)
    assert r.shape == (4, 5)
    expect = -nxt[..., 6:9].norm(dim=-1) - 0.01 * act.norm(dim=-1)
    torch.testing.assert_close(r, expect)
    assert task.unsafe(obs).shape == (4, 5) and task.unsafe(obs).dtype == torch.bool
    safe = torch.zeros(23)
    safe[0:3] = torch.tensor([-0.3, 0.0, 0.4])  # spoon 0.3 m in front of the head
    safe[16:19] = torch.tensor([0.0, 0.0, 0.4])
    assert not task.unsafe(safe)
    touching = safe.clone()
    touching[22] = 3.0
    assert task.unsafe(touching)
    close = safe.clone()
    close[0:3] = safe[16:19] + torch.tensor([-(fsc.HEAD_RADIUS + UNSAFE_MARGIN) + 0.005, 0.0, 0.0])
    assert task.unsafe(close)
    assert task.unsafe_np(close.numpy()) is True
    # the mouth target itself lies outside the proxy, so feeding is possible while "safe"
    assert np.linalg.norm(fsc.MOUTH_IN_HEAD) > fsc.HEAD_RADIUS + UNSAFE_MARGIN


def test_constructor_rejects_bad_arguments():
    for kwargs in ({"episode_steps": 0}, {"substeps": 0}, {"max_joint_speed": 0.0},
                   {"disturbance_scale": -1.0}, {"render_mode": "human"}):
        with pytest.raises(ValueError):
            FeedingEnv(**kwargs)
