"""Every knob of the service, the workers and the local stack, read from the environment.

One settings object serves the API, the workers and the CLI so that a worker on another
machine needs nothing but the same three URLs (``REDIS_URL``, ``DATABASE_URL``,
``ARTIFACT_URL``) to join a deployment.  The three URLs keep their conventional
unprefixed names; everything else is ``CASRL_*``.
"""

from __future__ import annotations

import re
from functools import lru_cache
from pathlib import Path
from typing import Annotated

from pydantic import AliasChoices, Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

_QUEUE_NAME = re.compile(r"^[a-z][a-z0-9_-]{0,31}$")


def _split_csv(value: object) -> object:
    if isinstance(value, str):
        return [item.strip() for item in value.split(",") if item.strip()]
    return value


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CASRL_", extra="ignore", populate_by_name=True)

    data_dir: Path = Field(Path("casrl-data"), description="local state: SQLite file, artifacts, embedded Redis")
    redis_url: str = Field(
        "redis://127.0.0.1:6379/0", validation_alias=AliasChoices("REDIS_URL", "CASRL_REDIS_URL", "redis_url")
    )
    database_url: str | None = Field(
        None,
        validation_alias=AliasChoices("DATABASE_URL", "CASRL_DATABASE_URL", "database_url"),
        description="SQLAlchemy URL; None = SQLite under data_dir",
    )
    artifact_url: str | None = Field(
        None,
        validation_alias=AliasChoices("ARTIFACT_URL", "CASRL_ARTIFACT_URL", "artifact_url"),
        description="fsspec URL (a directory or s3://bucket/prefix); None = data_dir/artifacts",
    )
    #: options for the fsspec filesystem, e.g. {"endpoint_url": ...} for an S3-compatible server
    artifact_options: dict[str, object] = Field(default_factory=dict)

    api_keys: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="comma-separated; empty = no auth, bind to 127.0.0.1 only"
    )
    api_url: str = Field("http://127.0.0.1:8000", description="where the CLI finds the API")
    api_key: str | None = Field(None, description="the key the CLI sends")
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)

    queues: Annotated[list[str], NoDecode] = Field(default_factory=lambda: ["cpu"])
    default_queue: str = "cpu"
    gpu_queue: str = "gpu"
    max_attempts: int = Field(3, ge=1, le=100, description="executions a job may lose before it is failed")
    job_timeout_s: int = Field(7 * 24 * 3600, ge=10, description="RQ job_timeout; set explicitly (RQ's 180 s default is far too short)")
    result_ttl_s: int = Field(3600, ge=0, description="RQ keeps only a tiny summary; the DB keeps the results")
    heartbeat_s: float = Field(5.0, gt=0, description="how often a running job writes jobs.heartbeat_at")
    control_poll_s: float = Field(1.0, gt=0, description="how often a running job looks for a cancel request")
    reaper_timeout_s: float = Field(30.0, gt=0, description="a running job whose heartbeat is older is lost")
    pretrain_cache: bool = Field(
        True, description="workers reuse a seed's pre-training across jobs whose pre-training settings agree "
        "(CASRL_PRETRAIN_CACHE; entries under the artifact root's pretrain/)"
    )
    feasible_min: float = Field(
        100.0, ge=0, description="the least oracle return of a feasible episode: below it, returns are not read "
        "against the ceiling (CASRL_FEASIBLE_MIN; requests may override it with ?feasible_min=)"
    )
    reaper_interval_s: float = Field(10.0, gt=0, description="how often each reaper sweeps")
    api_reaper: bool = Field(True, description="run a reaper inside the API process too")
    db_outage_s: float = Field(
        300.0, gt=0, description="how long a job waits out a database it cannot reach or write (down, restarting, "
        "disk full) before it gives up; its heartbeat goes on in Redis meanwhile, so it is not declared lost"
    )
    artifact_outage_s: float = Field(
        300.0, gt=0, description="how long a job waits out an artifact store it cannot write (full, read-only)"
    )
    health_min_free_bytes: int = Field(
        1 << 20, ge=0, description="/health calls a SQLite database unwritable when its filesystem has less free"
    )
    worker_threads: int | None = Field(None, ge=1, le=256, description="torch threads when a spec sets none")
    preload: bool = Field(True, description="import the library in the worker parent so each fork starts warm")
    runner: str = Field("casrl:run", description="module:function the job calls; the library's run() by default")

    max_jobs_per_experiment: int = Field(10_000, ge=1)
    max_grid_cells: int = Field(400, ge=1)
    import_max_bytes: int = Field(
        4 << 30, ge=1, description="what an uploaded export may unpack to, counted while it unpacks (the upload itself is capped at 2 GiB)"
    )
    import_max_members: int = Field(50_000, ge=1, description="how many files and folders an uploaded export may hold")

    @field_validator("api_keys", "queues", mode="before")
    @classmethod
    def _csv(cls, value: object) -> object:
        return _split_csv(value)

    @field_validator("queues")
    @classmethod
    def _queue_names(cls, value: list[str]) -> list[str]:
        for name in value:
            if not _QUEUE_NAME.match(name):
                raise ValueError(f"bad queue name {name!r}")
        return value

    @property
    def resolved_database_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'casrl.db').resolve()}"

    @property
    def resolved_artifact_url(self) -> str:
        if self.artifact_url:
            return self.artifact_url
        return str((self.data_dir / "artifacts").resolve())

    @property
    def auth_enabled(self) -> bool:
        return bool(self.api_keys)


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings (tests build their own ``Settings`` and pass it down)."""
    return Settings()
