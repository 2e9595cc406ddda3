"""``--wait``: one progress bar per method, counting episodes, until every job has ended."""

from __future__ import annotations

import time
from typing import Any

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from service.cli.app import console

ENDED = ("finished", "failed", "cancelled")


def wait_for(client: Any, experiment_id: str, poll: float = 0.5, timeout: float | None = None) -> dict[str, Any]:
    """Per-method progress bars (episodes stored of episodes planned) until every job has ended;
    returns the final experiment.

    Follows the experiment's server-sent events (``/experiments/{id}/events?until=done``):
    each event redraws the bars (at most every ``poll`` seconds) and the stream's
    ``done`` event ends the wait.  A dropped connection resumes from the last event id.
    A server without the stream is polled instead.
    """
    import httpx

    from service.cli.sse_client import follow

    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("episodes"),
               TextColumn("{task.fields[status]}"), TimeElapsedColumn())
    bars: dict[tuple[str, str], Any] = {}
    start = time.monotonic()
    with Progress(*columns, console=console) as progress:

        def draw() -> dict[str, Any]:
            exp = client.experiment(experiment_id)
            for m in exp.get("methods") or []:
                key = (m["env"], m["method"])
                p = m["progress"]
                total = p.get("episodes_total") or None
                if key not in bars:
                    bars[key] = progress.add_task(f"{m['method']} on {m['env']}", total=total, status="")
                c = p["counts"]
                status = f"{c['finished']}/{p['total']} jobs done, {c['running']} running, {c['failed']} failed"
                progress.update(bars[key], total=total, completed=int(p.get("episodes_done") or 0), status=status)
            return exp

        exp = draw()
        if exp["progress"]["status"] in ENDED:
            return exp
        try:
            drawn = time.monotonic()
            for ev in follow(client.http, experiment_id, after=None, until_done=True, timeout=timeout):
                if ev.event == "done" or time.monotonic() - drawn >= poll:
                    exp, drawn = draw(), time.monotonic()
            return exp
        except httpx.HTTPStatusError:
            pass  # no event stream on this server: poll
        while True:
            exp = draw()
            if exp["progress"]["status"] in ENDED:
                return exp
            if timeout is not None and time.monotonic() - start > timeout:
                raise TimeoutError(f"experiment {experiment_id} still {exp['progress']['status']} after {timeout}s")
            time.sleep(max(poll, 1.0))
