"""A small HTTP client for the CLI (and scripts): the API is the only way in."""

from __future__ import annotations

import time
import uuid
from typing import Any

import httpx


class ApiError(RuntimeError):
    def __init__(self, status: int, body: Any) -> None:
        message = body.get("message") or body.get("detail") if isinstance(body, dict) else body
        super().__init__(f"HTTP {status}: {message}")
        self.status = status
        self.body = body


class ApiClient:
    #: seconds a figure may take to render (a study's figures take longer than the 30 s of other requests);
    #: None sends no per-request timeout: an in-process client (``casrl report --store``) has no network to wait on,
    #: and Starlette's TestClient warns about every request that names one
    figure_timeout: float | None = 120.0

    def __init__(self, base_url: str, api_key: str | None = None, timeout: float = 30.0) -> None:
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.http = httpx.Client(base_url=base_url.rstrip("/"), headers=headers, timeout=timeout)

    def _json(self, response: httpx.Response) -> Any:
        try:
            body = response.json()
        except ValueError:
            body = response.text
        if response.status_code >= 400:
            raise ApiError(response.status_code, body)
        return body

    def submit(self, spec: dict[str, Any], idempotency_key: str | None = None, retries: int = 3) -> dict[str, Any]:
        """POST /experiments; connection errors are retried with the same key (no duplicates)."""
        key = idempotency_key or uuid.uuid4().hex
        for attempt in range(retries + 1):
            try:
                return self._json(self.http.post("/experiments", json=spec, headers={"Idempotency-Key": key}))
            except httpx.TransportError:
                if attempt == retries:
                    raise
                time.sleep(0.5 * (attempt + 1))
        raise AssertionError("unreachable")

    def experiment(self, experiment_id: str) -> dict[str, Any]:
        return self._json(self.http.get(f"/experiments/{experiment_id}"))

    def experiments(self, limit: int = 20, offset: int = 0) -> dict[str, Any]:
        return self._json(self.http.get("/experiments", params={"limit": limit, "offset": offset}))

    def jobs(self, experiment_id: str) -> list[dict[str, Any]]:
        items: list[dict[str, Any]] = []
        offset = 0
        while True:
            page = self._json(self.http.get(f"/experiments/{experiment_id}/jobs", params={"limit": 1000, "offset": offset}))
            items += page["items"]
            offset += len(page["items"])
            if not page["items"] or offset >= page["total"]:
                return items

    def job(self, job_id: str) -> dict[str, Any]:
        return self._json(self.http.get(f"/jobs/{job_id}"))

    def cancel(self, experiment_id: str, keep_running: bool = False) -> dict[str, Any]:
        """POST /experiments/{id}/cancel; ``keep_running``: only the queued jobs (a drain)."""
        params = {"keep_running": "true"} if keep_running else {}
        return self._json(self.http.post(f"/experiments/{experiment_id}/cancel", params=params))

    def promote(self, job_id: str) -> dict[str, Any]:
        """POST /jobs/{id}/promote: the queued job goes to the head of its queue."""
        return self._json(self.http.post(f"/jobs/{job_id}/promote"))

    def result(self, experiment_id: str, endpoint: str, **params: Any) -> Any:
        """One results endpoint as JSON: ``summary``, ``curves``, ``heatmap``, ``model-error``, ``claims``."""
        return self._json(self.http.get(f"/experiments/{experiment_id}/{endpoint}", params=params))

    def result_text(self, experiment_id: str, endpoint: str, **params: Any) -> str:
        """A text rendering of a result (``claims.md``, ``summary.md``)."""
        response = self.http.get(f"/experiments/{experiment_id}/{endpoint}", params=params)
        if response.status_code >= 400:
            self._json(response)  # raises ApiError with the server's message
        return response.text

    def figure(self, experiment_id: str, endpoint: str, fmt: str, **params: Any) -> bytes | str:
        """A figure's bytes, or the server's reason (a str) when it does not exist for this experiment (422)."""
        timeout = {} if self.figure_timeout is None else {"timeout": self.figure_timeout}
        response = self.http.get(f"/experiments/{experiment_id}/{endpoint}.{fmt}", params=params, **timeout)
        if response.status_code == 422:  # e.g. no grid
            return str(response.json().get("detail"))
        if response.status_code >= 400:
            self._json(response)
        return response.content

    def health(self) -> dict[str, Any]:
        response = self.http.get("/health")
        return response.json()
