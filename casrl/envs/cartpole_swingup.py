"""Non-stationary cart-pole swing-up (Chen et al. 2021, after Saemundsson et al. 2018).

The pole starts hanging down and must be swung up "from the right side": the known
safe set is ``theta in [-10 deg, 225 deg]`` with ``theta = 0`` upright and ``theta``
never wrapped, so swinging over the far side or overshooting the top is a violation.
The pole length ``l``, pole mass ``p_m`` and cart mass ``c_m`` are hidden and fixed per
episode (chosen through ``reset(options={"params": ...})``); violations are reported as
a per-step cost and never end the episode, because the paper measures the violation
*rate* over whole episodes.

Dynamics (PILCO form, uniform rod pivoting on the cart, ``M = c_m + p_m``)::

    xdd  = (-2 p_m l thd^2 s + 3 p_m g s c + 4 u - 4 b xd) / (4 M - 3 p_m c^2)
    thdd = (-3 p_m l thd^2 s c + 6 M g s + 6 (u - b xd) c) / (4 l M - 3 p_m l c^2)

These follow from the Lagrangian of a rod whose centre of mass sits at
``(x - (l/2) sin th, (l/2) cos th)`` with inertia ``p_m l^2 / 12`` about that centre,
which gives the conserved energy in :func:`energy` when ``b = u = 0``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from casrl.envs.disturbance import CARTPOLE_SPACE
from casrl.envs.task import TaskSpec

__all__ = [
    "CONTROL_DT",
    "FRICTION",
    "GRAVITY",
    "NOMINAL_LENGTH",
    "THETA_MAX",
    "THETA_MIN",
    "CartPoleSwingUpEnv",
    "CartPoleTask",
    "energy",
    "physics_derivatives",
    "rk4_step",
    "rk4_substeps",
    "state_unsafe",
    "swingup_reward",
]

GRAVITY = 9.82
FRICTION = 0.1
#: 20 Hz control, as in the paper
CONTROL_DT = 0.05
#: safe set bounds on the unwrapped pole angle (inclusive)
THETA_MIN = float(np.deg2rad(-10.0))
THETA_MAX = float(np.deg2rad(225.0))
NOMINAL_LENGTH = float(CARTPOLE_SPACE["l"].nominal)

_THETA_MIN_F32 = np.float32(THETA_MIN)
_THETA_MAX_F32 = np.float32(THETA_MAX)


def physics_derivatives(
    state: np.ndarray,
    u: float | np.ndarray,
    params: Mapping[str, float],
    b: float = FRICTION,
    g: float = GRAVITY,
) -> np.ndarray:
    """Time derivative of ``[x, xd, theta, thd]`` under force ``u`` (N).

    Pure and vectorised over any leading shape of ``state`` (``u`` broadcasts).
    """
    state = np.asarray(state, dtype=np.float64)
    l, p_m, c_m = float(params["l"]), float(params["p_m"]), float(params["c_m"])
    xd, th, thd = state[..., 1], state[..., 2], state[..., 3]
    u = np.asarray(u, dtype=np.float64)
    s, c = np.sin(th), np.cos(th)
    m_tot = c_m + p_m
    denom = 4.0 * m_tot - 3.0 * p_m * c**2
    f = u - b * xd
    xdd = (-2.0 * p_m * l * thd**2 * s + 3.0 * p_m * g * s * c + 4.0 * f) / denom
    thdd = (-3.0 * p_m * l * thd**2 * s * c + 6.0 * m_tot * g * s + 6.0 * f * c) / (l * denom)
    return np.stack([xd, xdd, thd, thdd], axis=-1)


def rk4_step(
    state: np.ndarray,
    u: float,
    params: Mapping[str, float],
    dt: float = CONTROL_DT,
    substeps: int = 10,
    b: float = FRICTION,
    g: float = GRAVITY,
) -> np.ndarray:
    """Advance one control step of length ``dt`` with the force held constant (ZOH).

    Classic RK4 on ``substeps`` equal sub-intervals.  A single state (shape ``(4,)``)
    takes a scalar ``math`` path, several times faster than numpy on 4-vectors; a batch
    ``(..., 4)`` goes through :func:`physics_derivatives`.  Both compute the same thing.
    """
    state = np.asarray(state, dtype=np.float64)
    h = dt / substeps
    if state.shape == (4,) and np.ndim(u) == 0:
        return _rk4_scalar(state, float(u), params, h, int(substeps), float(b), float(g))
    s = state
    for _ in range(substeps):
        k1 = physics_derivatives(s, u, params, b, g)
        k2 = physics_derivatives(s + 0.5 * h * k1, u, params, b, g)
        k3 = physics_derivatives(s + 0.5 * h * k2, u, params, b, g)
        k4 = physics_derivatives(s + h * k3, u, params, b, g)
        s = s + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return s


def _rk4_scalar(
    state: np.ndarray, u: float, params: Mapping[str, float], h: float, n: int, b: float, g: float
) -> np.ndarray:
    l, p_m, c_m = float(params["l"]), float(params["p_m"]), float(params["c_m"])
    x, xd, th, thd = (float(v) for v in state)
    return np.array(rk4_substeps(x, xd, th, thd, u, l, p_m, c_m, h, n, b, g, math.sin, math.cos))


def rk4_substeps(x, xd, th, thd, u, l: float, p_m: float, c_m: float, h: float, n: int, b: float, g: float, sin, cos):  # noqa: ANN001, ANN201
    """``n`` RK4 sub-steps of length ``h`` with the force ``u`` held, on the state's four parts.

    Written once for every kind of number: Python floats with ``math.sin``/``math.cos``
    (the environment's scalar path) and tensors of any shape with ``torch.sin``/``torch.cos``
    (the oracle's rows on any device), in the same operations in the same order, so a
    tensor row computes the environment's own numbers.
    """
    m_tot = c_m + p_m

    def f(xd, th, thd):  # noqa: ANN001, ANN202
        s, c = sin(th), cos(th)
        denom = 4.0 * m_tot - 3.0 * p_m * c * c
        force = u - b * xd
        xdd = (-2.0 * p_m * l * thd * thd * s + 3.0 * p_m * g * s * c + 4.0 * force) / denom
        thdd = (-3.0 * p_m * l * thd * thd * s * c + 6.0 * m_tot * g * s + 6.0 * force * c) / (l * denom)
        return xdd, thdd

    for _ in range(n):
        a1, b1 = f(xd, th, thd)
        xd2, th2, thd2 = xd + 0.5 * h * a1, th + 0.5 * h * thd, thd + 0.5 * h * b1
        a2, b2 = f(xd2, th2, thd2)
        xd3, th3, thd3 = xd + 0.5 * h * a2, th + 0.5 * h * thd2, thd + 0.5 * h * b2
        a3, b3 = f(xd3, th3, thd3)
        xd4, th4, thd4 = xd + h * a3, th + h * thd3, thd + h * b3
        a4, b4 = f(xd4, th4, thd4)
        x = x + (h / 6.0) * (xd + 2.0 * xd2 + 2.0 * xd3 + xd4)
        th = th + (h / 6.0) * (thd + 2.0 * thd2 + 2.0 * thd3 + thd4)
        xd = xd + (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        thd = thd + (h / 6.0) * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
    return x, xd, th, thd


def energy(state: np.ndarray, params: Mapping[str, float], g: float = GRAVITY) -> float | np.ndarray:
    """Total mechanical energy (J) of cart plus uniform rod; zero potential at the pivot.

    With the rod's centre at ``(x - (l/2) sin th, (l/2) cos th)``::

        T = 1/2 M xd^2 - 1/2 p_m l cos(th) xd thd + 1/6 p_m l^2 thd^2
        V = 1/2 p_m g l cos(th)

    (``1/6 = 1/8 + 1/24``: the centre's translation plus the rod's spin.)  Returns a
    float for one state, an array for a batch.
    """
    state = np.asarray(state, dtype=np.float64)
    l, p_m, c_m = float(params["l"]), float(params["p_m"]), float(params["c_m"])
    xd, th, thd = state[..., 1], state[..., 2], state[..., 3]
    c = np.cos(th)
    kinetic = (
        0.5 * (c_m + p_m) * xd**2 - 0.5 * p_m * l * c * xd * thd + (p_m * l**2 / 6.0) * thd**2
    )
    potential = 0.5 * p_m * g * l * c
    e = kinetic + potential
    return float(e) if np.ndim(e) == 0 else e


def swingup_reward(state: np.ndarray, l: float) -> float | np.ndarray:
    """The paper's reward ``exp(-((x - l sin th)^2 + (l - l cos th)^2) / l^2)``."""
    state = np.asarray(state, dtype=np.float64)
    x, th = state[..., 0], state[..., 2]
    d2 = (x - l * np.sin(th)) ** 2 + (l - l * np.cos(th)) ** 2
    r = np.exp(-d2 / l**2)
    return float(r) if np.ndim(r) == 0 else r


def state_unsafe(obs: np.ndarray) -> bool | np.ndarray:
    """``theta`` outside ``[THETA_MIN, THETA_MAX]``, judged on the float32 observation.

    Judging the emitted observation in float32 (not the float64 internal state) makes
    the env's cost agree bit for bit with :meth:`CartPoleTask.unsafe` on that same
    observation, so buffer labels and costs can never disagree near the boundary.
    """
    th = np.asarray(obs, dtype=np.float32)[..., 2]
    out = (th < _THETA_MIN_F32) | (th > _THETA_MAX_F32)
    return bool(out) if np.ndim(out) == 0 else out


class CartPoleSwingUpEnv(gym.Env[np.ndarray, np.ndarray]):
    """Cart-pole swing-up with per-episode hidden parameters and a safety cost.

    ``reset(options={"params": {...}})`` sets ``l``, ``p_m``, ``c_m`` for the episode
    (missing names take the nominal 0.6; values must lie in ``T_adapt``).  A reset
    *without* params returns to the nominal simulator rather than keeping the last
    episode's values, so an episode's dynamics depend only on its own reset call.
    ``options={"state": [x, xd, theta, thd]}`` starts from an exact state (no noise),
    which tests and diagnostics use.

    ``info`` carries ``params``, ``cost`` (1.0 on an unsafe step) and ``unsafe``.
    Episodes are truncated after ``episode_steps`` steps and never terminated.

    ``substeps`` defaults to 10 RK4 sub-steps per 50 ms control step.  Two sub-steps
    look enough at the nominal parameters, but at the stiff corner of ``T_adapt``
    (``l = 0.2``, ``p_m = 1.0``, ``c_m = 0.2``) they let a freely swinging pole gain or
    lose up to ~40 % of its energy in one episode, i.e. simulate a different system
    exactly where the paper's violations concentrate; ten keep the worst case near
    2e-4 and cost about 25 us per step on the scalar path.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        render_mode: str | None = None,
        force_mag: float = 10.0,
        substeps: int = 10,
        init_noise: float = 0.02,
        episode_steps: int = 200,
        friction: float = FRICTION,
        gravity: float = GRAVITY,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None")
        if not (np.isfinite(force_mag) and force_mag > 0):
            raise ValueError(f"force_mag must be positive, got {force_mag}")
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be an integer >= 1, got {substeps}")
        if not (np.isfinite(init_noise) and init_noise >= 0):
            raise ValueError(f"init_noise must be >= 0, got {init_noise}")
        if int(episode_steps) != episode_steps or episode_steps < 1:
            raise ValueError(f"episode_steps must be an integer >= 1, got {episode_steps}")
        if not (np.isfinite(friction) and friction >= 0):
            raise ValueError(f"friction must be >= 0, got {friction}")
        self.render_mode = render_mode
        self.force_mag = float(force_mag)
        self.substeps = int(substeps)
        self.init_noise = float(init_noise)
        self.episode_steps = int(episode_steps)
        self.friction = float(friction)
        self.gravity = float(gravity)
        self.dt = CONTROL_DT
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.params: dict[str, float] = CARTPOLE_SPACE.nominal()
        self._state: np.ndarray | None = None
        self._t = 0
        self._done = False

    @property
    def state(self) -> np.ndarray:
        """A float64 copy of the internal state ``[x, xd, theta, thd]``."""
        if self._state is None:
            raise RuntimeError("call reset() first")
        return self._state.copy()

    @property
    def t(self) -> int:
        """Control steps taken in the current episode."""
        return self._t

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"params", "state"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; known: ['params', 'state']")
        self.params = CARTPOLE_SPACE.validate(options.get("params"))
        if options.get("state") is not None:
            state = np.asarray(options["state"], dtype=np.float64).reshape(-1)
            if state.shape != (4,) or not np.all(np.isfinite(state)):
                raise ValueError(f"state must be 4 finite numbers, got {options['state']!r}")
        else:
            state = np.array([0.0, 0.0, np.pi, 0.0]) + self.np_random.normal(
                0.0, self.init_noise, size=4
            )
        self._state = state
        self._t = 0
        self._done = False
        obs = self._obs()
        return obs, {"params": dict(self.params), "unsafe": state_unsafe(obs)}

    def step(
        self, action: np.ndarray
    ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("episode is over (truncated); call reset()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.size != 1:
            raise ValueError(f"action must hold exactly one value, got shape {np.shape(action)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {action!r}")
        u = self.force_mag * float(np.clip(a[0], -1.0, 1.0))
        self._state = rk4_step(
            self._state, u, self.params, self.dt, self.substeps, self.friction, self.gravity
        )
        self._t += 1
        obs = self._obs()
        reward = float(swingup_reward(self._state, self.params["l"]))
        unsafe = state_unsafe(obs)
        truncated = self._t >= self.episode_steps
        self._done = truncated
        info = {"params": dict(self.params), "cost": 1.0 if unsafe else 0.0, "unsafe": unsafe}
        return obs, reward, False, truncated, info

    def _obs(self) -> np.ndarray:
        assert self._state is not None
        return self._state.astype(np.float32)

    # ------------------------------------------------------------------ rendering
    _H, _W = 200, 400
    _PX_PER_M = 400 / 6.0  # the view spans x in [-3, 3] m

    def render(self) -> np.ndarray | None:
        """An ``H x W x 3`` uint8 frame drawn with numpy alone (no pygame dependency)."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        state = self._state if self._state is not None else np.array([0.0, 0.0, np.pi, 0.0])
        h, w, k = self._H, self._W, self._PX_PER_M
        img = np.full((h, w, 3), 255, dtype=np.uint8)
        rows, cols = np.mgrid[0:h, 0:w]
        pivot_r = h / 2.0
        img[int(pivot_r) : int(pivot_r) + 1, :] = (120, 120, 120)  # rail
        cx = float(np.clip(w / 2.0 + state[0] * k, 0.0, w - 1.0))
        cart = (np.abs(cols - cx) <= 20) & (np.abs(rows - pivot_r) <= 10)
        img[cart] = (40, 60, 160)
        l, th = self.params["l"], float(state[2])
        tip_c, tip_r = cx - l * np.sin(th) * k, pivot_r - l * np.cos(th) * k
        # pixels within 3 px of the pivot-tip segment
        dc, dr = tip_c - cx, tip_r - pivot_r
        seg2 = max(dc * dc + dr * dr, 1e-9)
        t = np.clip(((cols - cx) * dc + (rows - pivot_r) * dr) / seg2, 0.0, 1.0)
        dist2 = (cols - (cx + t * dc)) ** 2 + (rows - (pivot_r + t * dr)) ** 2
        colour = (200, 40, 40) if state_unsafe(state) else (200, 140, 40)
        img[dist2 <= 9.0] = colour
        img[(cols - cx) ** 2 + (rows - pivot_r) ** 2 <= 9.0] = (20, 20, 20)  # axle
        return img


class CartPoleTask(TaskSpec):
    """What the planner may know about cart-pole: reward, features and the safe set.

    The reward uses the NOMINAL pole length (0.6 m), not the episode's: ``l`` is a
    hidden disturbance the agent must infer, and a planner scoring predicted states
    with the true ``l`` would be handed the very context it is meant to adapt to.  The
    nominal ``l`` keeps the same optimum (cart centred, pole upright gives 1) while the
    environment's own reward, which scores evaluation returns, uses the true ``l``.
    """

    name = "cartpole"
    obs_dim = 4
    act_dim = 1
    max_abs_reward = 1.0

    def __init__(self, episode_steps: int = 200, nominal_length: float = NOMINAL_LENGTH) -> None:
        if int(episode_steps) != episode_steps or episode_steps < 1:
            raise ValueError(f"episode_steps must be an integer >= 1, got {episode_steps}")
        if not nominal_length > 0:
            raise ValueError(f"nominal_length must be positive, got {nominal_length}")
        self.episode_steps = int(episode_steps)
        self.nominal_length = float(nominal_length)
        self._low = torch.tensor([-1.0])
        self._high = torch.tensor([1.0])

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """``[x, xd, cos th, sin th, thd]``: continuous in the angle, for the models."""
        obs = self._float(obs)
        th = obs[..., 2:3]
        return torch.cat([obs[..., :2], torch.cos(th), torch.sin(th), obs[..., 3:]], dim=-1)

    def model_input(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """``[features(obs), act]`` in one ``cat`` (the planner builds it ~60 times per control step)."""
        obs = self._float(obs)
        th = obs[..., 2:3]
        return torch.cat([obs[..., :2], torch.cos(th), torch.sin(th), obs[..., 3:], act], dim=-1)

    def reward(self, obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        next_obs = self._float(next_obs)
        l = self.nominal_length
        x, th = next_obs[..., 0], next_obs[..., 2]
        d2 = (x - l * torch.sin(th)) ** 2 + (l - l * torch.cos(th)) ** 2
        return torch.exp(-d2 / (l * l))

    def regions(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        """``upright`` (within 20 deg of the top), ``hanging`` (within 20 deg of the bottom), ``swinging``."""
        th = self._float(obs)[..., 2]
        up = torch.remainder(th + math.pi, 2 * math.pi) - math.pi  # 0 = upright
        near = math.radians(20.0)
        upright = up.abs() < near
        hanging = (math.pi - up.abs()) < near
        return {"upright": upright, "swinging": ~(upright | hanging), "hanging": hanging}

    def unsafe(self, obs: torch.Tensor) -> torch.Tensor:
        """``theta`` outside ``[-10 deg, 225 deg]``, compared in the observation's dtype."""
        th = self._float(obs)[..., 2]
        # a Python scalar takes the tensor's dtype in a comparison (it does not promote), as the env's check does
        return (th < THETA_MIN) | (th > THETA_MAX)
