"""The oracle: the experiment's own planner on the TRUE dynamics of each episode.

A reference, not a learner.  It answers "how much of this episode can the planner do
at all?", so every learned method's return can be read against the ceiling of its own
draw: the same CEM/iCEM settings, horizon, constraint (the [-10 deg, 225 deg] window on
the predicted states, lambda, CVaR), the same planning reward (with the nominal pole
length, as every method plans with), and the same episode schedule (so at a seed it
meets the same disturbance draws and initial states as every other method) -- but its
predictions are the simulator's own RK4 with the episode's hidden parameters, which
the run loop reveals to it alone (:meth:`Method.reveal`).

It learns nothing and has no pre-training phase.  Its predictions are exact and
deterministic, so every particle of a candidate is the same trajectory: the planner
runs one row per candidate (``learned_per = 1``) and counts it for all of them, which
leaves fractions and CVaR exactly those of the duplicated rollout.

With ``eval.lockstep`` and ``method.lockstep`` it plays a job's evaluation cells together
(docs/lockstep.md), each cell's rows integrated on that cell's parameters; opt-in,
because an oracle job with ``eval.lockstep`` alone has always evaluated in sequence.

Only the cart-pole has one: a feeding oracle would need a pybullet simulator per
planner row (docs/results.md, "The ceiling").
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any, ClassVar, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from casrl.buffer import Episode
from casrl.config import Config
from casrl.envs.cartpole_dynamics import CartPoleDynamics
from casrl.envs.cartpole_swingup import CartPoleSwingUpEnv, CartPoleTask
from casrl.envs.task import TaskSpec
from casrl.methods.base import LockstepCell, Method
from casrl.planning.mpc import MPCPlanner
from casrl.planning.rollout import TrajectoryStep

#: the environment's constructor arguments that change its dynamics; the oracle takes the same values
DYNAMICS_KWARGS = ("force_mag", "substeps", "friction", "gravity")


class OracleSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    backend: Literal["auto", "cpu", "torch"] = Field(
        "auto", description="true-dynamics kernel: cpu = one compiled loop over rows, torch = any device; auto picks by device"
    )
    true_reward: bool = Field(
        False, description="plan with the episode's true pole length in the reward too (every method, the oracle included, "
        "plans with the nominal 0.6 by default); a diagnostic of how much of the ceiling the nominal reward costs"
    )
    lockstep: bool = Field(
        False, description="with eval.lockstep, play the evaluation cells together too (each on its own episode's "
        "dynamics and random stream, one planner call per control step); off by default because an oracle job "
        "with eval.lockstep has always evaluated in sequence, and its run key must keep meaning those numbers"
    )


class Oracle(Method):
    name = "oracle"
    pretrains = False
    envs: ClassVar[tuple[str, ...]] = ("cartpole",)
    settings_model = OracleSettings
    checkpointed = ("planner", "dev_gen")
    lockstep = True

    @classmethod
    def validate_config(cls, cfg: Config) -> None:
        super().validate_config(cfg)
        settings = OracleSettings.model_validate(cfg.method)
        if settings.lockstep and settings.true_reward:
            raise ValueError("method.lockstep and method.true_reward together: lockstep cells share one planning "
                             "reward, and true_reward gives each episode its own; set one")

    @classmethod
    def plays_lockstep(cls, cfg: Config) -> bool:
        return cfg.eval.lockstep and OracleSettings.model_validate(cfg.method).lockstep

    def __init__(self, cfg: Config, task: TaskSpec, device: torch.device, seed: int) -> None:
        super().__init__(cfg, task, device, seed)
        settings = self.settings = OracleSettings.model_validate(cfg.method)
        self.dynamics = CartPoleDynamics(**dynamics_kwargs(cfg.env.kwargs), backend=settings.backend)
        self.dev_gen = self.generator if device.type == "cpu" else torch.Generator(device=device).manual_seed(seed)
        # deterministic rows: one per candidate, whatever the propagation settings say
        planner_cfg = cfg.planner.model_copy(update={"propagation": "ts_inf"})
        self.planner = MPCPlanner(task, cfg.cem, planner_cfg, self.dev_gen, 1, device, learned_per=1, prior_per=1)
        self.step = TrajectoryStep(self.dynamics.trajectory)

    def reveal(self, params: Mapping[str, float]) -> None:
        self.dynamics.set_params(params)
        if self.settings.true_reward:
            self.planner.task = CartPoleTask(self.task.episode_steps, nominal_length=float(params["l"]))

    def begin_episode(self, phase: str) -> None:
        self.planner.reset()

    def act(self, obs: np.ndarray, phase: str) -> np.ndarray:
        action = self.planner.plan(torch.as_tensor(obs), self.step, with_prior=False)
        return action.cpu().numpy().astype(np.float32)

    # ---- lockstep evaluation (method.lockstep) -------------------------------------------
    def lockstep_cells(self, seeds: list[int]) -> list[LockstepCell]:
        return [self.new_cell(seed, self.planner.low, self.planner.high) for seed in seeds]

    def reveal_cell(self, cell: LockstepCell, params: Mapping[str, float]) -> None:
        cell.params = {k: float(params[k]) for k in ("l", "p_m", "c_m")}

    def act_many(self, cells: list[LockstepCell], obs: np.ndarray, phase: str) -> np.ndarray:
        if any(c.params is None for c in cells):
            raise AssertionError("a lockstep cell's episode was not revealed")
        step = TrajectoryStep(self.dynamics.for_cells([c.params for c in cells]))
        actions = self.planner.plan_many(torch.as_tensor(np.asarray(obs)), step, False, [c.cem for c in cells])
        return actions.cpu().numpy().astype(np.float32)

    def observe_cell(self, cell: LockstepCell, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray,
                     unsafe: bool) -> None:
        pass  # the true dynamics need no context

    def end_episode(self, episode: Episode, phase: str) -> dict[str, float]:
        return {}

    def prediction_errors(self, episode: Episode) -> tuple[float, float]:
        return float("nan"), float("nan")  # no learned model to score


def dynamics_kwargs(env_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """The environment's dynamics constants: its constructor's defaults, then the run's ``env.kwargs``."""
    defaults = {
        name: p.default for name, p in inspect.signature(CartPoleSwingUpEnv.__init__).parameters.items()
        if name in DYNAMICS_KWARGS
    }
    return {**defaults, **{k: v for k, v in env_kwargs.items() if k in DYNAMICS_KWARGS}}
