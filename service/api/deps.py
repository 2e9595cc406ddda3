"""Shared request plumbing for the routes."""

from __future__ import annotations

from fastapi import Request

from service.api.context import ServiceContext
from service.experiments.submit import EXPERIMENT_ID

__all__ = ["EXPERIMENT_ID", "JOB_ID", "ctx", "served_queues"]
JOB_ID = r"^job_[0-9a-f]{24}$"


def ctx(request: Request) -> ServiceContext:
    return request.app.state.ctx


def served_queues(c: ServiceContext) -> set[str] | None:
    """The logical queues some live worker serves; None when Redis cannot say."""
    try:
        return c.queue.served_queues()
    except Exception:  # noqa: BLE001 - a status read never fails on Redis
        return None
