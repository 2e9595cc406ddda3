"""``casrl report``: an experiment's figures, summary, curves and claims saved in a folder.

It reads the results endpoints, from a running API or (``--store``) from an in-process
app on the store itself, so a report needs no server.
"""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Annotated, Any

import typer

from service.cli.app import api_client, app, console, settings_from

#: (file stem, endpoint, query) of every figure a report holds
REPORT_FIGURES: tuple[tuple[str, str, dict[str, str]], ...] = (
    ("curves-adapt", "curves", {"metric": "return,violation_rate", "phase": "adapt"}),
    ("curves-model-error", "curves", {"metric": "mse_safe,mse_unsafe", "phase": "adapt"}),
    ("heatmap-return", "heatmap", {"metric": "return"}),
    ("heatmap-violation_rate", "heatmap", {"metric": "violation_rate"}),
    ("model-error", "model-error", {}),
)
#: the figures of returns read against the oracle's ceiling, only for an experiment that holds oracle jobs
CEILING_FIGURES: tuple[tuple[str, str, dict[str, str]], ...] = (
    ("curves-normalized", "curves", {"metric": "normalized_return,regret", "phase": "adapt"}),
    ("heatmap-normalized_return", "heatmap", {"metric": "normalized_return"}),
    ("heatmap-oracle_return", "heatmap", {"metric": "oracle_return", "method": "oracle"}),
)
#: (file stem, endpoint) of every JSON answer a report holds
REPORT_JSON = (
    ("summary", "summary"), ("curves", "curves"), ("model-error", "model-error"), ("claims", "claims"), ("cost", "cost"),
)


class Include(str, Enum):
    """Which jobs a report reads (the results endpoints' ``include``)."""

    all = "all"
    finished = "finished"


def _experiment_ref(ref: str) -> str:
    """An experiment id, or an export folder (its manifest names the experiment)."""
    path = Path(ref)
    if path.is_dir():
        from service.results.transfer import ExportError, read_manifest

        try:
            return str(read_manifest(path)["experiment"]["id"])
        except ExportError as exc:
            console.print(f"[red]{exc}[/red]")
            raise typer.Exit(2) from exc
    return ref


def store_client(database_url: str | None) -> Any:
    """An API client over an in-process app on the store itself: a report needs no server.

    The app's start-up (which also announces the deployment in Redis) is not run: the
    results routes need only the database, migrated here.

    Starlette's TestClient warns at import that it would rather run on ``httpx2`` than on
    ``httpx``: a note about the dependency's own transport, which changes nothing in a
    report, so that one warning (matched by its text) is silenced here, and nothing else.
    """
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"Using `httpx` with `starlette\.testclient` is deprecated")
        from fastapi.testclient import TestClient

    from service.api.app import create_app
    from service.cli.client import ApiClient
    from service.core.db import Database, migrate

    settings = settings_from(database_url=database_url, api_reaper=False)
    migrate(Database.from_url(settings.resolved_database_url).engine)
    client = ApiClient.__new__(ApiClient)
    client.http = TestClient(create_app(settings, reaper=False), base_url="http://store")
    client.figure_timeout = None  # in-process: no network to time out on
    return client


@app.command()
def report(
    experiment: Annotated[str, typer.Argument(help="an experiment id, or an export folder (casrl export)")],
    out: Annotated[Path, typer.Option("--out", help="folder for the figures (created if missing)")] = Path("report"),
    api_url: Annotated[str | None, typer.Option(help="API base URL (CASRL_API_URL)")] = None,
    api_key: Annotated[str | None, typer.Option(help="API key (CASRL_API_KEY)")] = None,
    formats: Annotated[str, typer.Option(help="comma-separated figure formats")] = "png,svg",
    store: Annotated[bool, typer.Option("--store", help="read the store (DATABASE_URL) in this process instead of asking the API")] = False,
    database_url: Annotated[str | None, typer.Option(help="with --store: this database instead of DATABASE_URL")] = None,
    include: Annotated[Include, typer.Option(
        "--include", help="finished: only jobs that stored their whole schedule (a study still running); all: every job's rows",
    )] = Include.all,
) -> None:
    """Save an experiment's figures (curves, heatmaps, model error), its summary and its claims table in a folder."""
    from service.cli.client import ApiError

    experiment_id = _experiment_ref(experiment)
    client = store_client(database_url) if store else api_client(api_url, api_key)
    try:
        written = save_report(client, experiment_id, out, [f.strip() for f in formats.split(",") if f.strip()], include.value)
    except ApiError as exc:
        console.print(f"[red]report failed:[/red] {exc}")
        raise typer.Exit(1) from exc
    for path in written:
        print(path)
    console.print(f"{len(written)} files in {out}")


def save_report(client: Any, experiment_id: str, out: Path, formats: list[str], include: str = "all") -> list[Path]:
    """Fetches each figure in each format, the summary, curves and claims as JSON, and the claims
    and summary tables as markdown, every one over the same jobs (``include``); returns the files written."""
    out.mkdir(parents=True, exist_ok=True)
    client.experiment(experiment_id)  # a clear 404 before anything is written
    written: list[Path] = []
    answers = {}
    for name, endpoint in REPORT_JSON:
        path = out / f"{name}.json"
        answers[name] = client.result(experiment_id, endpoint, include=include)
        path.write_text(json.dumps(answers[name], indent=2))
        written.append(path)
    figures = REPORT_FIGURES + (CEILING_FIGURES if answers["summary"].get("feasible_min") is not None else ())
    for name in ("claims.md", "summary.md"):
        path = out / name
        path.write_text(client.result_text(experiment_id, name, include=include))
        written.append(path)
    for stem, endpoint, query in figures:
        for fmt in formats:
            figure = client.figure(experiment_id, endpoint, fmt, include=include, **query)
            if isinstance(figure, str):  # e.g. no grid: that figure does not exist for this experiment
                console.print(f"[yellow]skipped {stem}.{fmt}:[/yellow] {figure}")
                continue
            path = out / f"{stem}.{fmt}"
            path.write_bytes(figure)
            written.append(path)
    return written
