"""Shared request plumbing for the routes."""

from __future__ import annotations

from fastapi import Request

from service.api.context import ServiceContext

EXPERIMENT_ID = r"^exp_[0-9a-f]{16}$"
JOB_ID = r"^job_[0-9a-f]{24}$"


def ctx(request: Request) -> ServiceContext:
    return request.app.state.ctx
