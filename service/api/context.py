"""What a request handler needs, built once per process from the settings."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

from service.core.artifacts import ArtifactStore, open_store
from service.core.db import Database
from service.core.queue import JobQueue
from service.core.settings import Settings
from service.results.cache import MetricCache


@dataclass
class ServiceContext:
    settings: Settings
    #: the results' metric columns: one per process, made with the context (no lock, no app.state)
    metric_cache: MetricCache = field(default_factory=MetricCache)

    @cached_property
    def db(self) -> Database:
        return Database.from_url(self.settings.resolved_database_url)

    @cached_property
    def queue(self) -> JobQueue:
        return JobQueue.from_settings(self.settings)

    @cached_property
    def artifacts(self) -> ArtifactStore:
        return open_store(self.settings.resolved_artifact_url, self.settings.artifact_options)
