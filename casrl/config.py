"""The full configuration tree of a run, its presets, and dotted overrides.

One pydantic tree with ``extra="forbid"`` everywhere, so a typo in ``--set`` or in a
service spec fails loudly with the offending key instead of being silently ignored.
Presets are plain nested dicts merged in order: defaults < preset < env preset <
method preset < user overrides.
"""

from __future__ import annotations

import copy
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field

from casrl.planning.cem import CEMConfig
from casrl.planning.mpc import PlannerConfig


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class EnvConfig(_Strict):
    episode_steps: int | None = Field(None, ge=1, description="None = the environment's own (200)")
    kwargs: dict[str, Any] = Field(default_factory=dict, description="extra constructor arguments")


class EnsembleConfig(_Strict):
    members: int = Field(5, ge=1)
    hidden: list[int] = Field(default_factory=lambda: [200, 200, 200])
    lr: float = Field(1e-3, gt=0)
    weight_decay: float = Field(1e-5, ge=0)
    epochs: int = Field(20, ge=1, description="epochs per fit")
    max_grad_steps: int | None = Field(2000, ge=1, description="cap on gradient steps per fit")
    batch_size: int = Field(256, ge=1)
    holdout: float = Field(0.1, ge=0, lt=1)


class ANPConfig(_Strict):
    hidden: list[int] = Field(default_factory=lambda: [128, 128])
    latent_dim: int = Field(8, ge=1)
    det_dim: int = Field(8, ge=1)
    heads: int = Field(2, ge=1)
    lr: float = Field(2e-4, gt=0)
    updates_per_episode: int = Field(100, ge=0)
    batch_episodes: int = Field(8, ge=1)
    max_context: int = Field(100, ge=2)
    extra_targets: int = Field(50, ge=0)
    replay_episodes: int = Field(100, ge=1)
    prioritized: bool = True
    sample_noise: bool = Field(True, description="sample g's aleatoric noise in rollouts (else use its mean)")
    pretrain_updates: int = Field(200, ge=0, description="updates on T_pre data so g starts near zero residual")


class PretrainConfig(_Strict):
    random_episodes: int = Field(3, ge=0, description="uniform-random-action episodes in T_pre")
    mpc_episodes: int = Field(3, ge=0, description="unconstrained MPC episodes on h in T_pre")


class EvalConfig(_Strict):
    mode: Literal["grid", "sample"] = "grid"
    grid_size: int | dict[str, int] = 3
    grid_axes: list[str] | None = None
    episodes_per_cell: int = Field(1, ge=1)
    sample_episodes: int = Field(10, ge=0, description="fresh T_adapt episodes in 'sample' mode")


class Config(_Strict):
    env: EnvConfig = Field(default_factory=EnvConfig)
    pretrain: PretrainConfig = Field(default_factory=PretrainConfig)
    adapt_episodes: int = Field(30, ge=0)
    eval: EvalConfig = Field(default_factory=EvalConfig)
    ensemble: EnsembleConfig = Field(default_factory=EnsembleConfig)
    anp: ANPConfig = Field(default_factory=ANPConfig)
    cem: CEMConfig = Field(default_factory=CEMConfig)
    planner: PlannerConfig = Field(default_factory=PlannerConfig)
    method: dict[str, Any] = Field(default_factory=dict, description="method-specific settings")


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
    # the paper's settings (Sec. VI) and the REFERENCE starting points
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

#: per-environment preset tweaks, applied after PRESETS[preset]
ENV_PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "cartpole": {"paper": {"anp": {"lr": 2e-4}}},
    "feeding": {
        "smoke": {"env": {"episode_steps": 10}, "eval": {"grid_size": 2, "grid_axes": ["a_f", "a_theta"]}},
        "paper": {"anp": {"lr": 1e-4}, "eval": {"grid_size": 5, "grid_axes": ["a_f", "a_theta"]}},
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
    data = deep_merge(data, ENV_PRESETS.get(env, {}).get(preset, {}))
    if method_preset:
        data = deep_merge(data, method_preset.get("all", {}))
        data = deep_merge(data, method_preset.get(preset, {}))
    data = deep_merge(data, dotted_to_nested(overrides or {}))
    if episodes is not None:
        data["adapt_episodes"] = episodes
    return Config.model_validate(data)
