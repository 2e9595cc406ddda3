"""What a researcher submits: one experiment = environments x methods x seeds.

Everything is checked before a single job exists: unknown names, bad override keys
(the library's config tree forbids extras, so it is asked to build each job's config),
job counts and grid sizes.  A spec that passes here produces jobs that can start.

Text is checked too: a NUL character or a lone surrogate in the name or anywhere in the
overrides is refused, because neither can be stored (PostgreSQL's text and JSONB hold no
NUL, and a lone surrogate has no UTF-8 encoding), so such a spec would otherwise fail
when its rows are written, as a 500.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, StrictInt, field_validator, model_validator

from casrl.config import ConfigKeyError, EvalConfig, PresetName
from casrl.spec import RunSpec

MAX_JOBS = 10_000
MAX_GRID_CELLS = 400
MAX_GRID_AXIS = 50
MAX_SEED = 2**31 - 1
_DOTTED = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")
_DEVICE = r"^(cpu|auto|cuda(:[0-9]{1,2})?)$"
_QUEUE = r"^[a-z][a-z0-9_-]{0,31}$"


def known_envs() -> list[str]:
    from casrl import available_envs

    return sorted(available_envs())


def known_methods() -> list[str]:
    from casrl import available_methods

    return sorted(available_methods())


def _enum(names: Any) -> Any:
    """Known names in the OpenAPI schema, looked up when the schema is generated."""

    def extra(schema: dict[str, Any]) -> None:
        schema["enum"] = names()

    return extra


EnvName = Annotated[str, Field(json_schema_extra=_enum(known_envs), max_length=64)]


def non_finite_path(value: Any, path: str = "") -> str | None:
    """The path of the first NaN or infinity inside ``value``, or None.

    JSON has no such numbers, but Python's parser accepts ``NaN`` and ``Infinity``; they
    must be refused here (a 422), never reach the database (PostgreSQL's JSONB rejects
    them) or a job.
    """
    if isinstance(value, float) and not math.isfinite(value):
        return path or "value"
    if isinstance(value, dict):
        for k, v in value.items():
            found = non_finite_path(v, f"{path}.{k}" if path else str(k))
            if found:
                return found
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            found = non_finite_path(v, f"{path}.{i}" if path else str(i))
            if found:
                return found
    return None


def _unstorable(text: str) -> str | None:
    """Why ``text`` cannot be stored (a NUL, a lone surrogate), or None."""
    if "\x00" in text:
        return "contains a NUL character (\\u0000), which cannot be stored"
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return "contains a lone surrogate (e.g. \\ud800), which is not valid Unicode text"
    return None


def unstorable_text_path(value: Any, path: str = "") -> tuple[str, str] | None:
    """``(path, reason)`` of the first string (value or mapping key) inside ``value`` that cannot be stored."""
    if isinstance(value, str):
        reason = _unstorable(value)
        return (path or "value", reason) if reason else None
    if isinstance(value, dict):
        for k, v in value.items():
            here = f"{path}.{k}" if path else str(k)
            if isinstance(k, str) and (reason := _unstorable(k)):
                return (f"{path} key {k!r}" if path else f"key {k!r}", reason)
            if found := unstorable_text_path(v, here):
                return found
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            if found := unstorable_text_path(v, f"{path}.{i}" if path else str(i)):
                return found
    return None


def _check_text(value: str) -> str:
    reason = _unstorable(value)
    if reason:
        raise ValueError(reason)
    return value


def _check_overrides(value: dict[str, Any]) -> dict[str, Any]:
    if len(value) > 200:
        raise ValueError("at most 200 override keys")
    for key in value:
        if not _DOTTED.match(key):
            raise ValueError(f"override key {key!r} is not a dotted name like 'cem.population'")
    bad = non_finite_path(value)
    if bad:
        raise ValueError(f"{bad}: NaN and infinity are not accepted")
    text = unstorable_text_path(value)
    if text:
        raise ValueError(f"{text[0]}: {text[1]}")
    if len(json.dumps(value, default=str)) > 20_000:
        raise ValueError("overrides too large (over 20,000 characters as JSON)")
    return value


class MethodSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(
        ..., description="method name, see casrl.available_methods()", max_length=64, json_schema_extra=_enum(known_methods)
    )
    overrides: dict[str, Any] = Field(
        default_factory=dict, description="dotted config keys for this method only, over the experiment's"
    )

    @field_validator("name")
    @classmethod
    def _known(cls, v: str) -> str:
        known = known_methods()
        if v not in known:
            raise ValueError(f"unknown method {v!r}; known: {known}")
        return v

    @field_validator("overrides")
    @classmethod
    def _overrides(cls, v: dict[str, Any]) -> dict[str, Any]:
        return _check_overrides(v)


class EvalGrid(EvalConfig):
    """The final evaluation over the disturbance space (the paper's heatmaps): the library's
    ``EvalConfig``, with the spec's field names (``size``, ``axes``) and the service's bounds.

    ``sample_episodes`` left out keeps the preset's.
    """

    model_config = ConfigDict(extra="forbid", validate_by_name=True, validate_by_alias=True, serialize_by_alias=True)

    grid_size: int | dict[str, int] = Field(3, alias="size", description="points per axis, or {axis: points}")
    grid_axes: list[str] | None = Field(None, alias="axes", description="parameters to vary; default: all of the environment's")
    episodes_per_cell: int = Field(1, ge=1, le=100)
    sample_episodes: int | None = Field(  # type: ignore[assignment]
        None, ge=0, le=10_000, description="episodes in 'sample' mode"
    )

    @field_validator("grid_size")
    @classmethod
    def _sizes(cls, v: int | dict[str, int]) -> int | dict[str, int]:
        sizes = v.values() if isinstance(v, dict) else [v]
        if isinstance(v, dict) and not v:
            raise ValueError("size mapping must name at least one axis")
        for n in sizes:
            if not 1 <= n <= MAX_GRID_AXIS:
                raise ValueError(f"grid size per axis must be in [1, {MAX_GRID_AXIS}], got {n}")
        return v

    def overrides(self) -> dict[str, Any]:
        """The dotted ``eval.*`` keys this grid sets (mode, size and episodes per cell always)."""
        data = self.model_dump(by_alias=False, exclude_none=True)
        out = {f"eval.{k}": data[k] for k in ("mode", "grid_size", "episodes_per_cell")}
        out.update({f"eval.{k}": data[k] for k in ("grid_axes", "sample_episodes") if k in data})
        if data.get("lockstep"):  # off stays out of the overrides, so earlier specs keep their run keys
            out["eval.lockstep"] = True
        return out


class Resources(BaseModel):
    model_config = ConfigDict(extra="forbid")

    device: str = Field("cpu", pattern=_DEVICE, description="'cpu', 'auto', 'cuda' or 'cuda:N'; resolved in the work-horse")
    threads: int | None = Field(None, ge=1, le=64, description="torch threads per job; None = the worker's default")
    queue: str | None = Field(None, pattern=_QUEUE, description="worker queue; default 'cpu', or 'gpu' for a cuda device")
    timeout_s: int | None = Field(None, ge=60, le=30 * 24 * 3600, description="per-job time limit")


class ExperimentSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field("experiment", min_length=1, max_length=200)
    env: EnvName | list[EnvName] = Field(..., description="environment name(s), see casrl.available_envs()")
    methods: list[MethodSpec] = Field(..., min_length=1, max_length=32, description="names or {name, overrides}")
    seeds: StrictInt | list[StrictInt] = Field(1, description="a count (seeds 0..n-1) or an explicit list")
    episodes: StrictInt | None = Field(
        None, ge=1, le=100_000, description="adaptive episodes (an integer, not a boolean); None keeps the preset's"
    )
    preset: PresetName = "smoke"
    overrides: dict[str, Any] = Field(default_factory=dict, description="dotted config keys for every job")
    grid: EvalGrid | None = None
    resources: Resources = Field(default_factory=Resources)
    priority: Literal["low", "normal", "high"] = "normal"

    @field_validator("name")
    @classmethod
    def _storable_name(cls, v: str) -> str:
        return _check_text(v)

    @field_validator("env")
    @classmethod
    def _envs(cls, v: str | list[str]) -> str | list[str]:
        names = [v] if isinstance(v, str) else v
        if not names:
            raise ValueError("at least one environment")
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate environments in {names}")
        known = known_envs()
        for name in names:
            if name not in known:
                raise ValueError(f"unknown environment {name!r}; known: {known}")
        return v

    @field_validator("methods", mode="before")
    @classmethod
    def _method_shorthand(cls, v: Any) -> Any:
        if isinstance(v, str):
            v = [v]
        if isinstance(v, list):
            return [{"name": m} if isinstance(m, str) else m for m in v]
        return v

    @field_validator("methods")
    @classmethod
    def _unique_methods(cls, v: list[MethodSpec]) -> list[MethodSpec]:
        names = [m.name for m in v]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate methods in {names}")
        return v

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, v: int | list[int]) -> int | list[int]:
        if isinstance(v, int):
            if not 1 <= v <= MAX_JOBS:
                raise ValueError(f"seed count must be in [1, {MAX_JOBS}], got {v}")
            return v
        if not v:
            raise ValueError("seed list must not be empty")
        if len(set(v)) != len(v):
            raise ValueError("seed list has duplicates")
        for s in v:
            if not 0 <= s <= MAX_SEED:
                raise ValueError(f"seeds must be in [0, {MAX_SEED}], got {s}")
        return v

    @field_validator("overrides")
    @classmethod
    def _overrides(cls, v: dict[str, Any]) -> dict[str, Any]:
        return _check_overrides(v)

    @model_validator(mode="after")
    def _bounds(self) -> ExperimentSpec:
        n_jobs = len(self.envs) * len(self.methods) * len(self.seed_list)
        if n_jobs > MAX_JOBS:
            raise ValueError(f"seeds: {n_jobs} jobs (envs x methods x seeds) exceed the limit of {MAX_JOBS}")
        if self.grid is not None:
            for env in self.envs:
                cells = grid_cells(env, self.grid)
                if cells is not None and cells * self.grid.episodes_per_cell > MAX_GRID_CELLS:
                    raise ValueError(
                        f"grid: {cells} cells x {self.grid.episodes_per_cell} episodes for {env!r} "
                        f"exceed the limit of {MAX_GRID_CELLS} evaluation episodes"
                    )
        return self

    # ------------------------------------------------------------------ derived
    @property
    def envs(self) -> list[str]:
        return [self.env] if isinstance(self.env, str) else list(self.env)

    @property
    def seed_list(self) -> list[int]:
        return list(range(self.seeds)) if isinstance(self.seeds, int) else list(self.seeds)

    @property
    def job_count(self) -> int:
        return len(self.envs) * len(self.methods) * len(self.seed_list)

    def canonical_json(self) -> str:
        return json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))

    def spec_hash(self) -> str:
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()

    def queue(self) -> str:
        if self.resources.queue:
            return self.resources.queue
        return "gpu" if self.resources.device.startswith("cuda") else "cpu"

    def run_overrides(self, method: MethodSpec) -> dict[str, Any]:
        """Experiment overrides < grid < the method's own overrides."""
        out = dict(self.overrides)
        if self.grid is not None:
            out.update(self.grid.overrides())
        out.update(method.overrides)
        return out

    def expand(self) -> list[RunSpec]:
        """One ``casrl.RunSpec`` per (env, method, seed), in a stable order: the jobs' contract.

        Seed-major (every method at seed 0, then every method at seed 1, ...), because jobs are
        queued in this order: a study stopped part-way then holds complete method comparisons
        at fewer seeds rather than some methods at every seed and others at none.
        """
        runs = []
        for env in self.envs:
            for seed in self.seed_list:
                for method in self.methods:
                    overrides = self.run_overrides(method)
                    runs.append(
                        RunSpec(
                            env=env,
                            method=method.name,
                            seed=seed,
                            episodes=self.episodes,
                            preset=self.preset,
                            overrides=overrides,
                            device=self.resources.device,
                            threads=self.resources.threads,
                        )
                    )
        return runs

    def check_configs(self) -> None:
        """Builds each job's config once per (env, method) so a bad override fails at submission.

        Layers are added one at a time so the error names the layer that broke it.
        """
        grid = self.grid.overrides() if self.grid is not None else {}
        for env in self.envs:
            for i, method in enumerate(self.methods):
                layers = [
                    ("overrides", dict(self.overrides)),
                    ("grid", {**self.overrides, **grid}),
                    (f"methods.{i}.overrides", self.run_overrides(method)),
                ]
                for field, overrides in layers:
                    try:
                        cfg = _build_config(env, method.name, self.preset, overrides, self.episodes)
                    except ConfigKeyError as exc:  # a value the environment refuses: name the key
                        raise SpecError(_key_field(field, exc.key), exc.message) from exc
                    except ValueError as exc:  # pydantic.ValidationError is a ValueError
                        raise SpecError(field, _short(exc)) from exc
                self._check_size(env, i, method, cfg)

    def _check_size(self, env: str, i: int, method: MethodSpec, cfg: Any) -> None:
        """Refuses a job whose estimated memory exceeds one job's budget (``service.core.bounds``)."""
        from service.core import bounds

        try:
            from casrl.registry import make_task

            task = make_task(env)
            obs_dim, act_dim = int(task.obs_dim), int(task.act_dim)
        except Exception:  # noqa: BLE001 - an env whose task cannot be built here: assume a small one
            obs_dim, act_dim = 32, 8
        reference = _build_config(env, method.name, self.preset, {}, None)
        episodes = (
            _get_int(cfg, "pretrain.random_episodes") + _get_int(cfg, "pretrain.mpc_episodes")
            + _get_int(cfg, "adapt_episodes") + MAX_GRID_CELLS
        )
        message = bounds.check(cfg, reference, obs_dim, act_dim, episodes)
        if message is None:
            return
        key = message.split("=", 1)[0]
        if key in method.overrides:
            field = f"methods.{i}.overrides"
        elif key in self.overrides:
            field = "overrides"
        elif key == "adapt_episodes" and self.episodes is not None:
            field = "episodes"
        else:
            field = "preset"
        raise SpecError(field, message)


def _get_int(cfg: Any, path: str) -> int:
    node = cfg
    for part in path.split("."):
        node = getattr(node, part, 0)
    try:
        return int(node)
    except (TypeError, ValueError):
        return 0


def placement_warning(spec: ExperimentSpec, served: set[str]) -> str | None:
    """A warning when no live worker serves the spec's queue (the jobs would wait forever).

    Accepted anyway: a worker for that queue may be started later.
    """
    queue = spec.queue()
    if queue in served:
        return None
    from service.core.queue import waiting_for

    device = spec.resources.device
    return (
        f"resources: {waiting_for(queue, device)}: no live worker serves queue {queue!r} (device {device}); "
        f"start one with CASRL_QUEUES={queue} casrl worker"
    )


class SpecError(ValueError):
    """A spec that parsed but cannot run; ``field`` names the offending part."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


#: the grid's config keys by the spec's own field names
_GRID_FIELDS = {"eval.grid_axes": "grid.axes", "eval.grid_size": "grid.size"}


def _key_field(layer: str, key: str) -> str:
    """The spec field to blame for config ``key`` failing at ``layer`` of :meth:`ExperimentSpec.check_configs`.

    The grid layer's eval keys are the grid's own fields (``grid.axes``); an override
    layer's are ``<layer>.<key>`` (``overrides.env.kwargs``, ``methods.0.overrides.env.kwargs``).
    """
    if layer == "grid":
        return _GRID_FIELDS.get(key, layer)
    return f"{layer}.{key}"


def _short(exc: Exception) -> str:
    """pydantic's multi-line message, without its documentation links."""
    lines = [ln for ln in str(exc).splitlines() if "errors.pydantic.dev" not in ln]
    return " ".join(ln.strip() for ln in lines)[:1000]


def _build_config(env: str, method: str, preset: str, overrides: dict[str, Any], episodes: int | None) -> Any:
    """The library's own config resolution (presets, method preset, overrides), as a job would."""
    from casrl import resolve_config

    return resolve_config(RunSpec(env=env, method=method, preset=preset, overrides=overrides, episodes=episodes))


def grid_cells(env: str, grid: EvalGrid) -> int | None:
    """How many cells ``grid`` has for ``env`` (None when the env's space is unknown here)."""
    if grid.mode != "grid":
        return grid.sample_episodes or 0
    if isinstance(grid.grid_size, dict):
        return math.prod(grid.grid_size.values())
    n_axes = len(grid.grid_axes) if grid.grid_axes is not None else _space_size(env)
    if n_axes is None:
        return None
    return grid.grid_size**n_axes


def _space_size(env: str) -> int | None:
    try:
        from casrl.registry import disturbance_space

        return len(disturbance_space(env).names)
    except (ImportError, AttributeError, KeyError, ValueError):
        return None


def load_spec_file(path: str | Path) -> ExperimentSpec:
    """A YAML (or JSON) spec file for the CLI."""
    data = yaml.safe_load(Path(path).read_text())
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a spec file must hold a mapping")
    return ExperimentSpec.model_validate(data)
