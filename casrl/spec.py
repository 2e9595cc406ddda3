"""The one thing a caller hands the library: which run to do.

``RunSpec`` is all the service and the workers need to know about the library's
inputs; everything else (network sizes, planner settings) lives in the preset named
here plus dotted ``overrides`` (``{"cem.population": 100}``).
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator

from casrl.config import PresetName


class RunSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    env: str = Field("cartpole", description="environment name, see casrl.available_envs()")
    method: str = Field("casrl", description="method name, see casrl.available_methods()")
    seed: int = Field(0, ge=0, le=2**31 - 1)
    episodes: int | None = Field(None, ge=0, le=100_000, description="adaptive episodes; None keeps the preset's")
    preset: PresetName = Field("smoke", description="smoke (seconds), paper (the paper's settings), study (paper + study planner)")
    overrides: dict[str, Any] = Field(default_factory=dict, description="dotted config keys -> values")
    device: str = Field("cpu", description="'cpu', 'cuda', 'cuda:N' or 'auto'")
    threads: int | None = Field(None, ge=1, le=256, description="torch intra-op threads")

    @field_validator("env")
    @classmethod
    def _known_env(cls, v: str) -> str:
        from casrl.registry import available_envs

        if v not in available_envs():
            raise ValueError(f"unknown env {v!r}; known: {sorted(available_envs())}")
        return v

    @field_validator("method")
    @classmethod
    def _known_method(cls, v: str) -> str:
        from casrl.registry import available_methods

        if v not in available_methods():
            raise ValueError(f"unknown method {v!r}; known: {sorted(available_methods())}")
        return v
