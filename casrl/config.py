"""The full configuration tree of a run, its presets, and dotted overrides.

One pydantic tree with ``extra="forbid"`` everywhere, so a typo in ``--set`` or in a
service spec fails loudly with the offending key instead of being silently ignored.
Presets are plain nested dicts merged in order: defaults < preset < env preset <
method preset < user overrides.

The tree alone cannot see what depends on the environment: ``env.kwargs`` go to the
environment's constructor and ``eval.grid_*`` name its disturbance parameters.
:func:`build_config` checks both against the environment the run names (through the
registry), so a misspelt constructor argument or grid axis is refused when the run is
configured, by the library's CLI and the service alike, not when its job starts.
"""

from __future__ import annotations

import copy
import inspect
from typing import Any, Literal

import yaml
from pydantic import Field, model_validator

from casrl.config_section import Section
from casrl.planning.cem import CEMConfig
from casrl.planning.mpc import PlannerConfig




class EnvConfig(Section):
    episode_steps: int | None = Field(None, ge=1, description="None = the environment's own (200)")
    kwargs: dict[str, Any] = Field(default_factory=dict, description="extra constructor arguments")


class EnsembleConfig(Section):
    added_later = frozenset({"input_std_floor", "delta_std_floor", "refit_in_adapt", "holdout_split"})

    members: int = Field(5, ge=1, le=100)
    hidden: list[int] = Field(default_factory=lambda: [200, 200, 200])
    lr: float = Field(1e-3, gt=0)
    weight_decay: float = Field(1e-5, ge=0)
    epochs: int = Field(20, ge=1, description="epochs per fit")
    max_grad_steps: int | None = Field(2000, ge=1, description="cap on gradient steps per fit")
    batch_size: int = Field(256, ge=1)
    holdout: float = Field(0.1, ge=0, lt=1)
    holdout_split: Literal["redrawn", "fixed"] = Field(
        "redrawn", description="how h's holdout is chosen at each fit: 'redrawn' draws a new random split per fit "
        "(the recorded behaviour; h's weights carry over between fits, so most of a later fit's holdout was trained "
        "on in the previous one and early stopping reads a contaminated score); 'fixed' gives every transition one "
        "label for the whole run, from a hash of its input row, so a held-out transition is never trained on "
        "(docs/deviations.md)"
    )
    patience: int | None = Field(
        None, ge=1, description="early stopping: epochs without a better holdout NLL before stopping (None = off); "
        "the best weights are kept"
    )
    input_std_floor: float | None = Field(
        None, gt=0, description="least std (raw units) h's input normaliser scales a dimension by (None = off): on "
        "feeding the patient's head is static in T_pre (std 1e-4 to 1e-3), so adaptive head poses reach hundreds of "
        "sigmas for h and for g, which reads h's standardised inputs (docs/feeding.md)"
    )
    refit_in_adapt: bool = Field(
        False, description="CASRL: refit h on T_pre plus g's replay of adaptive episodes (the last anp.replay_episodes) after each one, as PETS does, and let g "
        "learn the residual of the current h (a deviation: the paper freezes h after T_pre; docs/probes.md)"
    )
    delta_std_floor: float | None = Field(
        None, gt=0, description="the same for h's targets, the per-step state changes; g's targets are residuals in "
        "these units, so a static dimension's floor also bounds g's targets"
    )


class ANPConfig(Section):
    added_later = frozenset({"input_clip", "evidence_gate", "replay_pretrain_pinned", "validation_gate", "residual_targets"})

    @model_validator(mode="after")
    def _heads_divide(self) -> ANPConfig:
        if self.det_dim % self.heads or self.latent_dim % self.heads:
            raise ValueError(f"anp.heads ({self.heads}) must divide anp.det_dim ({self.det_dim}) and anp.latent_dim ({self.latent_dim})")
        return self

    @model_validator(mode="after")
    def _one_gate(self) -> ANPConfig:
        if self.evidence_gate and self.validation_gate:
            raise ValueError("anp.evidence_gate and anp.validation_gate both scale g's residual; choose one")
        return self

    @model_validator(mode="after")
    def _pinned_needs_replay_pretrain(self) -> ANPConfig:
        if self.replay_pretrain_pinned and not self.replay_pretrain:
            raise ValueError("anp.replay_pretrain_pinned keeps T_pre in g's replay, so it needs anp.replay_pretrain: true")
        return self

    hidden: list[int] = Field(default_factory=lambda: [128, 128])
    latent_dim: int = Field(8, ge=1)
    det_dim: int = Field(8, ge=1)
    heads: int = Field(2, ge=1)
    lr: float = Field(2e-4, gt=0)
    updates_per_episode: int = Field(100, ge=0)
    min_total_updates: int = Field(
        0, ge=0, description="floor on g's adaptive updates over the run: per episode at least ceil(floor / adapt_episodes)"
    )
    batch_episodes: int = Field(8, ge=1)
    max_context: int | None = Field(
        100, ge=2, le=100_000, description="largest training context; None = planner.context_size (train as you plan)"
    )
    extra_targets: int = Field(50, ge=0)
    replay_episodes: int = Field(100, ge=1)
    prioritized: bool = True
    replay_pretrain: bool = Field(
        False, description="the T_pre episodes join g's replay at the start of adaptation (the paper's R starts empty)"
    )
    replay_pretrain_pinned: bool = Field(
        False, description="with replay_pretrain: the T_pre episodes stay in g's replay for the whole run, outside its cap "
        "(replay_episodes); without it, from adaptive episode replay_episodes - |T_pre| + 1 on, each new episode evicts one "
        "of them, and none is left after replay_episodes adaptive episodes"
    )
    residual_targets: bool = Field(
        False, description="draw g's extra targets in each episode with probability proportional to h's squared "
        "residual there, not uniformly (the context stays uniform): g's likelihood leans on the transitions where h is "
        "wrong, such as the few near upright at the long pole (a deviation; docs/probes.md, H11)"
    )
    sample_noise: bool = Field(True, description="sample g's aleatoric noise in rollouts (else use its mean)")
    input_clip: float | None = Field(
        None, gt=0, description="clip g's standardised inputs to +-this (None = off); feeding sets 5: h's normaliser is "
        "fitted on T_pre, where the patient's head does not move, so adaptive head poses reach hundreds of sigmas "
        "and g extrapolates (docs/feeding.md)"
    )
    pretrain_updates: int = Field(200, ge=0, description="updates on T_pre data so g starts near zero residual")
    evidence_gate: bool = Field(
        False, description="scale g's mean residual by w = max(0, 1 - r_pre / r_ctx), where r_ctx is the mean squared "
        "residual of h on the current episode's context and r_pre the same on T_pre (1 with an empty context): g "
        "corrects h only as far as the episode shows h to be wrong (a deviation; docs/probes.md, batch 8)"
    )
    validation_gate: bool = Field(
        False, description="scale g's mean residual by w = clip(sum y.mu / sum mu.mu, 0, 1) over the episode's context "
        "so far, where mu is g's prediction of each context transition from the transitions before it and y is h's "
        "residual there (1 before any): the least-squares share of g's correction that its held-out predictions in "
        "this episode earned (a deviation; docs/probes.md, batch 16)"
    )


class PretrainConfig(Section):
    random_episodes: int = Field(3, ge=0, description="uniform-random-action episodes in T_pre")
    mpc_episodes: int = Field(3, ge=0, description="unconstrained MPC episodes on h in T_pre")
    constrained_mpc_episodes: int = Field(
        0, ge=0, description="then MPC episodes on h with the state constraint on, so the data also hold safe balancing"
    )

    @property
    def episodes(self) -> int:
        return self.random_episodes + self.mpc_episodes + self.constrained_mpc_episodes


class EvalConfig(Section):
    added_later = frozenset({"lockstep"})

    mode: Literal["grid", "sample"] = "grid"
    grid_size: int | dict[str, int] = 3
    grid_axes: list[str] | None = None
    episodes_per_cell: int = Field(1, ge=1)
    sample_episodes: int = Field(10, ge=0, description="fresh T_adapt episodes in 'sample' mode")
    lockstep: bool = Field(
        False,
        description="run the evaluation episodes together, one batched plan per control step for all of them, each "
        "with its own environment, context, warm start and random stream (seeded by seed and evaluation index); "
        "model-based methods only, others evaluate in sequence (docs/lockstep.md)",
    )


class Config(Section):
    env: EnvConfig = Field(default_factory=EnvConfig)
    pretrain: PretrainConfig = Field(default_factory=PretrainConfig)
    adapt_episodes: int = Field(30, ge=0, le=100_000)
    eval: EvalConfig = Field(default_factory=EvalConfig)
    ensemble: EnsembleConfig = Field(default_factory=EnsembleConfig)
    anp: ANPConfig = Field(default_factory=ANPConfig)
    cem: CEMConfig = Field(default_factory=CEMConfig)
    planner: PlannerConfig = Field(default_factory=PlannerConfig)
    method: dict[str, Any] = Field(default_factory=dict, description="method-specific settings")

    @model_validator(mode="after")
    def _refit_once_per_episode(self) -> Config:
        if self.ensemble.refit_in_adapt and self.anp.replay_pretrain:
            raise ValueError(
                "ensemble.refit_in_adapt and anp.replay_pretrain together would fit h on the T_pre episodes twice "
                "(they would be both h's pre-training data and g's replay); set one"
            )
        return self

    @model_validator(mode="after")
    def _train_as_you_plan(self) -> Config:
        if self.anp.max_context is None:
            self.anp.max_context = max(2, self.planner.context_size)
        return self


PRESETS: dict[str, dict[str, Any]] = {
    # small enough to finish in well under a minute on 2 cores: the tests' and the CLI's default
    "smoke": {
        "env": {"episode_steps": 30},
        "pretrain": {"random_episodes": 2, "mpc_episodes": 1},
        "adapt_episodes": 2,
        "eval": {"grid_size": 2, "episodes_per_cell": 1},
        "ensemble": {"members": 2, "hidden": [32, 32], "epochs": 5, "max_grad_steps": 100},
        "anp": {"hidden": [32, 32], "updates_per_episode": 5, "pretrain_updates": 5, "batch_episodes": 2},
        "cem": {"population": 40, "elites": 5, "iterations": 2},
        "planner": {"horizon": 8, "particles": 4},
    },
    # the paper's settings (Sec. VI) and the public implementation's starting points
    "paper": {
        "pretrain": {"random_episodes": 5, "mpc_episodes": 10},
        "adapt_episodes": 100,
        "eval": {"grid_size": 5},
        # the paper: "a hidden size of [128, 128] for all MLP networks"
        "ensemble": {"members": 5, "hidden": [128, 128], "epochs": 50, "max_grad_steps": 5000},
        "anp": {"hidden": [128, 128], "latent_dim": 8, "det_dim": 8},
        "cem": {"population": 500, "elites": 50, "iterations": 5},
        "planner": {"horizon": 20, "particles": 20},
    },
}

#: planner budgets by name.  ``reference`` is the paper-scale planner (CEM, 500 x 20 particles);
#: ``study`` is the budget chosen by measurement for experiments on a few CPU cores (see
#: docs/results.md: same oracle return at ~1/50 of the compute)
PLANNER_PRESETS: dict[str, dict[str, Any]] = {
    "reference": {
        "cem": {"kind": "cem", "population": 500, "elites": 50, "iterations": 5},
        "planner": {"horizon": 20, "particles": 20, "context_size": 200},
    },
    "study": {
        "cem": {"kind": "icem", "population": 80, "elites": 10, "iterations": 3, "execute": "elite_mean", "noise_beta": 0.0},
        "planner": {
            "horizon": 20, "particles": 5, "context_size": 200,
            "learned_propagation": "member_mean", "prior_propagation": "member_mean",
            "common_random_numbers": True,
        },
    },
}

#: the documented deviations from the paper that the ``study`` preset makes besides its
#: planner (each is a named config value; docs/deviations.md lists them with their ablations)
STUDY_DEVIATIONS: dict[str, Any] = {
    "pretrain": {"random_episodes": 5, "mpc_episodes": 5, "constrained_mpc_episodes": 5},
    "ensemble": {"epochs": 200, "max_grad_steps": 20_000, "patience": 10},
    "anp": {"max_context": None, "min_total_updates": 3000},
}

#: per-environment preset tweaks, applied after PRESETS[preset]
ENV_PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "cartpole": {"paper": {"anp": {"lr": 2e-4}}},
    "feeding": {
        "smoke": {"env": {"episode_steps": 10}, "anp": {"input_clip": 5.0}, "eval": {"grid_size": 2, "grid_axes": ["a_f", "a_theta"]}},
        "paper": {"anp": {"lr": 1e-4, "input_clip": 5.0}, "eval": {"grid_size": 5, "grid_axes": ["a_f", "a_theta"]}},
    },
}


def deep_merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in update.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


PRESETS["study"] = deep_merge(deep_merge(PRESETS["paper"], PLANNER_PRESETS["study"]), STUDY_DEVIATIONS)
PresetName = Literal["smoke", "paper", "study"]
#: a preset that is another plus deviations takes that one's env and method tweaks
PRESET_FAMILY: dict[str, str] = {"study": "paper"}


def dotted_to_nested(overrides: dict[str, Any]) -> dict[str, Any]:
    """``{"cem.population": 100}`` -> ``{"cem": {"population": 100}}``."""
    nested: dict[str, Any] = {}
    for key, value in overrides.items():
        parts = key.split(".")
        if not all(parts):
            raise ValueError(f"bad override key {key!r}")
        node = nested
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"override {key!r} conflicts with another override")
        node[parts[-1]] = value
    return nested


def parse_set(items: list[str]) -> dict[str, Any]:
    """CLI ``--set key=value``; values are parsed as YAML (numbers, bools, lists)."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set expects key=value, got {item!r}")
        k, v = item.split("=", 1)
        out[k.strip()] = yaml.safe_load(v)
    return out


def build_config(
    env: str,
    preset: str,
    method_preset: dict[str, dict[str, Any]] | None = None,
    overrides: dict[str, Any] | None = None,
    episodes: int | None = None,
) -> Config:
    data: dict[str, Any] = {}
    data = deep_merge(data, PRESETS[preset])
    family = PRESET_FAMILY.get(preset, preset)  # env and method tweaks keyed by "paper" serve "study" too
    data = deep_merge(data, ENV_PRESETS.get(env, {}).get(family, {}))
    if method_preset:
        data = deep_merge(data, method_preset.get("all", {}))
        data = deep_merge(data, method_preset.get(family, {}))
    data = deep_merge(data, dotted_to_nested(overrides or {}))
    if episodes is not None:
        data["adapt_episodes"] = episodes
    cfg = Config.model_validate(data)
    check_for_env(env, cfg)
    return cfg


class ConfigKeyError(ValueError):
    """A configuration value the tree accepts but the run's environment does not.

    ``key`` is the dotted config path at fault (``env.kwargs``, ``eval.grid_axes``), so a
    caller (the service) can point at the field that set it.
    """

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}")
        self.key = key
        self.message = message


#: constructor arguments with a config key of their own (``make_env`` passes them itself)
_OWN_KEYS = {"episode_steps": "env.episode_steps"}


def check_for_env(env: str, cfg: Config) -> None:
    """Refuses ``env.kwargs`` the environment's constructor does not take and grid axes it does not have.

    Unknown environment names are left to the caller (``RunSpec`` refuses them).  Only
    names are checked: a value's range is the constructor's to judge.
    """
    from casrl.registry import available_envs, disturbance_space, env_entry, resolve

    if env not in available_envs():
        return
    kwargs = cfg.env.kwargs
    if kwargs:
        own = sorted(k for k in kwargs if k in _OWN_KEYS)
        if own:
            raise ConfigKeyError("env.kwargs", f"{own} are set by {[_OWN_KEYS[k] for k in own]}, not env.kwargs")
        params = inspect.signature(resolve(env_entry(env).env_class)).parameters
        takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
        accepted = sorted(
            name for name, p in params.items()
            if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY) and name not in _OWN_KEYS
        )
        unknown = sorted(k for k in kwargs if k not in accepted)
        if unknown and not takes_any:
            raise ConfigKeyError("env.kwargs", f"{env!r} takes no argument(s) {unknown}; it takes {accepted}")
    ev = cfg.eval
    if ev.mode == "grid":
        _check_grid(env, disturbance_space(env), ev)


def _check_grid(env: str, space: Any, ev: EvalConfig) -> None:
    """The grid's axes and sizes against the environment's disturbance space, keyed by the field at fault."""
    names = list(space.names)
    if ev.grid_axes is not None:
        unknown = [a for a in ev.grid_axes if a not in names]
        if unknown:
            raise ConfigKeyError("eval.grid_axes", f"{env!r} has no disturbance parameter(s) {unknown}; it has {names}")
    if isinstance(ev.grid_size, dict):
        unknown = [a for a in ev.grid_size if a not in names]
        if unknown:
            raise ConfigKeyError("eval.grid_size", f"{env!r} has no disturbance parameter(s) {unknown}; it has {names}")
    try:
        # the space's own rules (empty, duplicate or disagreeing axes, sizes below 1), as the schedule applies them
        space._resolve_sizes(ev.grid_size, ev.grid_axes)
    except ValueError as exc:
        raise ConfigKeyError("eval.grid_axes" if ev.grid_axes is not None else "eval.grid_size", str(exc)) from exc
