"""Following an experiment's server-sent events from Python (the CLI's ``--wait``).

A dropped connection is reopened with ``Last-Event-ID`` set to the last event seen, so
the caller sees every event once, in order, whatever the network does.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import httpx


@dataclass(frozen=True)
class Event:
    event: str
    id: str | None
    data: Any


def parse_sse(lines: Iterator[str]) -> Iterator[Event]:
    """Events from the lines of an SSE stream (comments and pings are skipped)."""
    kind, ident, data = "message", None, []
    for line in lines:
        if line == "":
            if data:
                text = "\n".join(data)
                try:
                    payload: Any = json.loads(text)
                except ValueError:
                    payload = text
                yield Event(kind, ident, payload)
            kind, ident, data = "message", None, []
            continue
        if line.startswith(":"):
            continue
        field, _, value = line.partition(":")
        value = value[1:] if value.startswith(" ") else value
        if field == "event":
            kind = value
        elif field == "data":
            data.append(value)
        elif field == "id":
            ident = value


def follow(
    http: httpx.Client,
    experiment_id: str,
    after: int | None = 0,
    until_done: bool = True,
    timeout: float | None = None,
    max_reconnects: int = 50,
) -> Iterator[Event]:
    """Yields the experiment's events after seq ``after`` (None: from now on).

    With ``until_done`` the stream ends with the server's ``done`` event, sent once every
    job has ended.
    """
    last: int | None = after
    failures = 0
    deadline = None if timeout is None else time.monotonic() + timeout
    base = {"until": "done"} if until_done else {}
    while True:
        headers = {"Accept": "text/event-stream"}
        params = dict(base)
        if last is None:
            params["from"] = "now"
        else:
            headers["Last-Event-ID"] = str(last)
        try:
            with http.stream(
                "GET", f"/experiments/{experiment_id}/events", params=params, headers=headers,
                timeout=httpx.Timeout(30.0, read=60.0),
            ) as response:
                if response.status_code >= 400:
                    response.read()
                    raise httpx.HTTPStatusError(f"HTTP {response.status_code}: {response.text[:300]}", request=response.request, response=response)
                for ev in parse_sse(_checked(response.iter_lines(), deadline, experiment_id, timeout)):
                    failures = 0
                    if ev.id is not None:
                        last = int(ev.id)
                    yield ev
                    if ev.event == "done":
                        return
            time.sleep(0.2)  # the server closed the stream without 'done' (a restart): reopen
        except httpx.TransportError:
            failures += 1
            if failures > max_reconnects:
                raise
            time.sleep(min(5.0, 0.2 * 2**failures))
        _check(deadline, experiment_id, timeout)


def _check(deadline: float | None, experiment_id: str, timeout: float | None) -> None:
    if deadline is not None and time.monotonic() > deadline:
        raise TimeoutError(f"experiment {experiment_id} not done after {timeout}s")


def _checked(lines: Iterator[str], deadline: float | None, experiment_id: str, timeout: float | None) -> Iterator[str]:
    """The stream's lines, with the deadline checked on each (pings arrive every 15 s)."""
    for line in lines:
        _check(deadline, experiment_id, timeout)
        yield line
