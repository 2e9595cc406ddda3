"""What a planner and a learned model may know about an environment.

The agent never sees the simulator's hidden parameters.  It sees a state vector, an
action box, the reward it can compute from predicted states, and the known safe set
(the paper assumes S_safe and A_safe are known a priori).  Keeping that knowledge in
one torch-native object lets every method plan on batched predicted states without
touching the simulator.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch


class TaskSpec(ABC):
    """Batched, differentiable-free description of a task for model-based planning.

    All tensor methods accept any leading batch shape ``(..., dim)`` and must not loop
    in Python over the batch: the planner calls them on population x particles rows.
    """

    name: str
    obs_dim: int
    act_dim: int
    episode_steps: int
    #: an upper bound on |r| per step; the planner's lambda must be >= max|r| * horizon
    max_abs_reward: float

    #: the action box; subclasses set these (or override the properties)
    _low: torch.Tensor
    _high: torch.Tensor

    @property
    def action_low(self) -> torch.Tensor:
        return self._low.clone()

    @property
    def action_high(self) -> torch.Tensor:
        return self._high.clone()

    @staticmethod
    def _float(x: torch.Tensor) -> torch.Tensor:
        """Accept integer or numpy input from callers; planners pass float tensors already."""
        x = torch.as_tensor(x)
        return x if x.is_floating_point() else x.to(torch.float32)

    @property
    def feature_dim(self) -> int:
        """Width of :meth:`features`; models take ``features(s) ++ a`` as input."""
        return int(self.features(torch.zeros(1, self.obs_dim)).shape[-1])

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """Model-input encoding of a state (e.g. an angle as cos/sin). Identity by default."""
        return obs

    def model_input(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """The dynamics models' input ``[features(obs), act]``; a task may build it in fewer ops."""
        return torch.cat([self.features(obs), act], -1)

    @abstractmethod
    def reward(self, obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """The reward the planner optimises, on predicted states; shape ``(...)``."""

    @abstractmethod
    def unsafe(self, obs: torch.Tensor) -> torch.Tensor:
        """Boolean ``(...)``: the state lies outside the known safe set S_safe."""

    def regions(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        """Named boolean masks over states, for model errors reported by state region.

        An i.i.d. holdout split averages over where the data happen to be; a planner
        fails where the model is poor, so diagnostics report each region apart.
        Empty by default.
        """
        return {}

    def unsafe_np(self, obs) -> bool:
        """Convenience for one numpy state (buffers label transitions with it)."""
        return bool(self.unsafe(torch.as_tensor(obs, dtype=torch.float32)).item())
