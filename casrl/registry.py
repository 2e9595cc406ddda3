"""Names -> environments and methods.  Adding a method is one module and one line here.

Entries are import paths, resolved on first use, so naming the feeding task does not
import pybullet for a cart-pole run (and the service can validate names cheaply).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

METHODS: dict[str, str] = {
    "casrl": "casrl.methods.casrl:CASRL",
    "casrl-no-prior": "casrl.methods.casrl:CASRLNoPrior",
    "casrl-no-pretrain": "casrl.methods.casrl:CASRLNoPretrain",
    "casrl-no-prioritized": "casrl.methods.casrl:CASRLNoPrioritized",
    "pets": "casrl.methods.pets:PETS",
    "maml": "casrl.methods.maml:MAML",
    "maml-no-pretrain": "casrl.methods.maml:MAMLNoPretrain",
    "pcpo": "casrl.methods.pcpo:PCPO",
    "oracle": "casrl.methods.oracle:Oracle",
}


@dataclass(frozen=True)
class EnvEntry:
    name: str
    gym_id: str
    env_class: str
    task_class: str
    space: str


ENVS: dict[str, EnvEntry] = {
    "cartpole": EnvEntry(
        "cartpole",
        "casrl/CartPoleSwingUp-v0",
        "casrl.envs.cartpole_swingup:CartPoleSwingUpEnv",
        "casrl.envs.cartpole_swingup:CartPoleTask",
        "casrl.envs.disturbance:CARTPOLE_SPACE",
    ),
    "feeding": EnvEntry(
        "feeding",
        "casrl/Feeding-v0",
        "casrl.envs.feeding:FeedingEnv",
        "casrl.envs.feeding:FeedingTask",
        "casrl.envs.feeding:FEEDING_SPACE",
    ),
}


def resolve(path: str) -> Any:
    module, _, attr = path.partition(":")
    return getattr(importlib.import_module(module), attr)


def available_envs() -> list[str]:
    return list(ENVS)


def available_methods() -> list[str]:
    return list(METHODS)


def method_class(name: str) -> Any:
    if name not in METHODS:
        raise KeyError(f"unknown method {name!r}; known: {sorted(METHODS)}")
    return resolve(METHODS[name])


def env_entry(name: str) -> EnvEntry:
    if name not in ENVS:
        raise KeyError(f"unknown env {name!r}; known: {sorted(ENVS)}")
    return ENVS[name]


def disturbance_space(name: str) -> Any:
    return resolve(env_entry(name).space)


def make_env(name: str, episode_steps: int | None = None, **kwargs: Any) -> Any:
    cls = resolve(env_entry(name).env_class)
    if episode_steps is not None:
        kwargs["episode_steps"] = episode_steps
    return cls(**kwargs)


def make_task(name: str, episode_steps: int | None = None) -> Any:
    cls = resolve(env_entry(name).task_class)
    return cls(episode_steps=episode_steps) if episode_steps is not None else cls()
