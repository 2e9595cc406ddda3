"""The method interface: what the run loop may ask of any algorithm.

The loop in :mod:`casrl.run` is the only place that sequences phases, writes
checkpoints and emits metrics; a method only acts, observes and learns.  That keeps
every method's metrics, checkpoints and resume semantics identical by construction.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch

from casrl.buffer import Episode
from casrl.config import Config
from casrl.envs.task import TaskSpec
from casrl.planning.cem import CEM


@dataclass
class LockstepCell:
    """One evaluation episode's own state in lockstep evaluation.

    ``context`` holds the method's per-episode context attributes (the recorded transitions
    and what is cached from them), swapped in while the cell is worked on; ``generator``
    draws this cell's latents and CEM noise, so a cell's numbers do not depend on which
    cells run beside it or in what order.  ``params`` is the episode's hidden parameters,
    kept only by a method that plans with them (:meth:`Method.reveal_cell`).
    """

    generator: torch.Generator
    cem: CEM
    context: dict[str, Any] = field(default_factory=dict)
    params: dict[str, float] | None = None


class Method(ABC):
    name: ClassVar[str]
    #: preset tweaks: {"all": {...}, "smoke": {...}, "paper": {...}} merged into the config
    preset: ClassVar[dict[str, dict[str, Any]]] = {}
    #: False for methods with no pre-training phase (the run loop skips it)
    pretrains: ClassVar[bool] = True
    #: pydantic model validating ``cfg.method`` (method-specific settings); None = must be empty
    settings_model: ClassVar[type | None] = None
    #: the environments the method can run on (None = all); checked when a run is configured
    envs: ClassVar[tuple[str, ...] | None] = None

    @classmethod
    def validate_settings(cls, settings: dict[str, Any]) -> None:
        """Fail at configuration time, not mid-job, on a misspelt method setting."""
        if cls.settings_model is not None:
            cls.settings_model.model_validate(settings)
        elif settings:
            raise ValueError(f"method {cls.name!r} takes no method.* settings, got {sorted(settings)}")

    @classmethod
    def validate_config(cls, cfg: Config) -> None:
        """Cross-field rules that depend on the method, checked when the config is resolved.

        Everything a constructor would reject must be rejected here, so a service
        answers 422 at submission instead of a worker failing minutes later.
        """
        cls.validate_settings(cfg.method)

    def __init__(self, cfg: Config, task: TaskSpec, device: torch.device, seed: int) -> None:
        self.cfg, self.task, self.device, self.seed = cfg, task, device, seed
        self.generator = torch.Generator(device="cpu").manual_seed(seed)
        self.np_rng = np.random.default_rng(seed)

    # ---- episode life cycle ---------------------------------------------------------
    @abstractmethod
    def begin_episode(self, phase: str) -> None:
        """A new episode with fresh (hidden) dynamics: drop the context, reset warm starts."""

    def reveal(self, params: Mapping[str, float]) -> None:
        """The episode's hidden parameters, handed over before it starts.

        Learning methods ignore them (adapting to what they hide is the task); only a
        privileged reference such as the oracle plans with them.
        """

    @abstractmethod
    def act(self, obs: np.ndarray, phase: str) -> np.ndarray: ...

    # ---- lockstep evaluation (eval.lockstep) ------------------------------------------
    #: True when the method can evaluate several episodes together (:meth:`lockstep_cells`)
    lockstep: ClassVar[bool] = False

    @classmethod
    def plays_lockstep(cls, cfg: Config) -> bool:
        """Whether a run of ``cfg`` evaluates in lockstep: ``eval.lockstep`` and a method that can."""
        return cfg.eval.lockstep and cls.lockstep

    def new_cell(self, seed: int, low: torch.Tensor, high: torch.Tensor) -> LockstepCell:
        """A lockstep cell with its own random stream and its own search, both from ``seed``."""
        gen = torch.Generator(device=self.device).manual_seed(seed)
        return LockstepCell(gen, CEM(self.cfg.cem, low, high, self.cfg.planner.horizon, gen))

    def reveal_cell(self, cell: Any, params: Mapping[str, float]) -> None:
        """:meth:`reveal` for one lockstep cell (learning methods ignore it)."""

    def lockstep_cells(self, seeds: list[int]) -> list[Any]:
        """One independent evaluation state per episode (context, warm start, random stream from its seed)."""
        raise NotImplementedError(f"{self.name} does not evaluate in lockstep")

    def act_many(self, cells: list[Any], obs: np.ndarray, phase: str) -> np.ndarray:
        """``(B, A)`` actions for the ``(B, D)`` states of ``cells``, planned together."""
        raise NotImplementedError(f"{self.name} does not evaluate in lockstep")

    def observe_cell(self, cell: Any, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, unsafe: bool) -> None:
        """:meth:`observe` for one lockstep cell."""
        raise NotImplementedError(f"{self.name} does not evaluate in lockstep")

    def observe(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, unsafe: bool) -> None:
        """Record a transition of the current episode (the context)."""

    @abstractmethod
    def end_episode(self, episode: Episode, phase: str) -> dict[str, float]:
        """Learn from the finished episode (not in eval); return training diagnostics."""

    def end_phase(self, phase: str) -> None:
        """Called once when a phase's last episode is done (e.g. freeze h after pretraining)."""

    @abstractmethod
    def prediction_errors(self, episode: Episode) -> tuple[float, float]:
        """One-step prediction MSE on (safe, unsafe) transitions, before learning from it.

        NaN where the episode has no transitions of that kind or the method has no model.
        """

    def component_errors(self, episode: Episode) -> dict[str, float]:
        """One-step errors of a model's parts on the same transitions, before learning from it, by metric name.

        Empty for a method of one model.  A method that adds a learned correction to a prior
        (CASRL: h + g) reports the prior alone here, so every episode says what the
        correction bought: ``prior_mse_safe - mse_safe``.
        """
        return {}

    # ---- checkpoints ----------------------------------------------------------------
    #: attributes a checkpoint holds, by name; each class lists only its own (the MRO adds them up)
    checkpointed: ClassVar[tuple[str, ...]] = ("generator", "np_rng")

    def _checkpointed(self) -> list[str]:
        names: list[str] = []
        for cls in reversed(type(self).__mro__):
            for name in cls.__dict__.get("checkpointed", ()):
                if name not in names:
                    names.append(name)
        return names

    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed run needs to produce the same numbers (models, optimisers, buffers, RNGs, counters)."""
        return {name: snapshot(getattr(self, name)) for name in self._checkpointed()}

    # ---- pre-training shared with other runs (casrl.pretrain_cache) -------------------
    #: the attributes a method's pre-training leaves behind that other methods' pre-training would
    #: compute identically; empty = its pre-training is its own (never cached)
    pretrain_shared: ClassVar[tuple[str, ...]] = ()

    def pretrain_signature(self) -> dict[str, Any] | None:
        """What decides this run's pre-training besides env and seed (the cache key's body), or None."""
        return None

    def pretrain_state(self) -> dict[str, Any]:
        return {name: snapshot(getattr(self, name)) for name in self.pretrain_shared}

    def load_pretrain_state(self, state: dict[str, Any]) -> None:
        for name in self.pretrain_shared:
            restored = restore(getattr(self, name), state[name])
            if restored is not None:
                setattr(self, name, restored)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name in self._checkpointed():
            restored = restore(getattr(self, name), state[name])
            if restored is not None:
                setattr(self, name, restored)


def snapshot(obj: Any) -> Any:
    """One attribute's checkpoint state: ``state_dict()`` of stateful objects, RNG states, or the value."""
    if isinstance(obj, torch.Generator):
        return obj.get_state()
    if isinstance(obj, np.random.Generator):
        return obj.bit_generator.state
    if hasattr(obj, "state_dict"):
        return obj.state_dict()
    return obj


def restore(current: Any, state: Any) -> Any:
    """Load ``state`` into a stateful attribute in place (returns None), or return the plain value to set."""
    if isinstance(current, torch.Generator):
        current.set_state(state)
    elif isinstance(current, np.random.Generator):
        current.bit_generator.state = state
    elif hasattr(current, "load_state_dict"):
        current.load_state_dict(state)
    else:
        return state
    return None


class ContextRecorder:
    """The current episode's transitions, kept for the models that condition on them.

    Mixed into the model-based methods: CASRL encodes them as the ANP context, MAML
    adapts on the last M of them.  ``reset_context`` starts a new episode.
    """

    np_rng: np.random.Generator
    task: TaskSpec

    def reset_context(self) -> None:
        self._ctx_obs: list[np.ndarray] = []
        self._ctx_act: list[np.ndarray] = []
        self._ctx_next: list[np.ndarray] = []

    def observe(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, unsafe: bool) -> None:
        self._ctx_obs.append(np.asarray(obs, dtype=np.float32))
        self._ctx_act.append(np.asarray(action, dtype=np.float32))
        self._ctx_next.append(np.asarray(next_obs, dtype=np.float32))

    def transitions_seen(self) -> int:
        """How many transitions of the current episode have been observed."""
        return len(self._ctx_obs)

    def recent_context(self, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """The last ``n`` transitions as ``(obs, act, next_obs)`` tensors, or None when there are none."""
        if not self._ctx_obs or n <= 0:
            return None
        return tuple(torch.as_tensor(np.stack(v[-n:])) for v in (self._ctx_obs, self._ctx_act, self._ctx_next))

    def random_action(self) -> np.ndarray:
        low, high = self.task.action_low.numpy(), self.task.action_high.numpy()
        return self.np_rng.uniform(low, high).astype(np.float32)


def masked_mse(pred: torch.Tensor, target: torch.Tensor, unsafe: torch.Tensor) -> tuple[float, float]:
    """Mean squared error over state dimensions, split into safe and unsafe transitions."""
    err = ((pred - target) ** 2).mean(-1)
    safe = err[~unsafe]
    bad = err[unsafe]
    return (
        float(safe.mean()) if safe.numel() else float("nan"),
        float(bad.mean()) if bad.numel() else float("nan"),
    )
