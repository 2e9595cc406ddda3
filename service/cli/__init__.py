"""The ``casrl`` command: the library's ``train`` plus the service's commands.

``serve``, ``worker``, ``submit``, ``status``, ``up``, ``report``, ``export`` and ``import`` are the service's.  ``train``
comes from ``casrl.cli`` and is mounted only when it can be asked for (``train`` itself,
or help): the worker parent must start without importing more than it needs, and never
initialises CUDA.
"""

from __future__ import annotations

import json
import logging
import statistics
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from service.core.settings import Settings

app = typer.Typer(help="casrl: Context-Aware Safe RL, as a library and an experiment service", add_completion=False, no_args_is_help=True)
console = Console(stderr=True)
SERVICE_COMMANDS = {"serve", "worker", "submit", "status", "up", "report", "export", "import"}


def _settings(**overrides: Any) -> Settings:
    return Settings(**{k: v for k, v in overrides.items() if v is not None})


def _logging() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # one line per poll of the API drowns the progress bars
    logging.getLogger("httpx").setLevel(logging.WARNING)


@app.command()
def serve(
    host: Annotated[str | None, typer.Option(help="bind address (127.0.0.1 unless API keys are set)")] = None,
    port: Annotated[int | None, typer.Option(help="port")] = None,
) -> None:
    """Run the HTTP API (uvicorn)."""
    from service.api.server import serve as run_server

    _logging()
    run_server(_settings(), host, port)


@app.command()
def worker(
    queues: Annotated[str | None, typer.Option(help="comma-separated logical queues, e.g. gpu,cpu")] = None,
    burst: Annotated[bool, typer.Option(help="exit when the queues are empty")] = False,
    threads: Annotated[int | None, typer.Option(help="torch threads per job when the spec sets none")] = None,
    name: Annotated[str | None, typer.Option(help="worker name (default host.pid)")] = None,
    reaper: Annotated[bool, typer.Option(help="run a reaper thread in this worker")] = True,
    max_jobs: Annotated[int | None, typer.Option(help="exit after this many jobs")] = None,
) -> None:
    """Run an RQ worker for casrl jobs."""
    from service.core.identity import ForeignStore
    from workers.worker import start_worker

    _logging()
    settings = _settings(worker_threads=threads)
    qs = [q.strip() for q in queues.split(",") if q.strip()] if queues else None
    try:
        start_worker(settings, qs, burst=burst, name=name, reaper=reaper, max_jobs=max_jobs)
    except ForeignStore as exc:  # never serve a deployment this worker cannot write for
        console.print(f"[red]casrl worker refuses to start:[/red] {exc}")
        raise typer.Exit(2) from exc


def _client(api_url: str | None, api_key: str | None) -> Any:
    from service.cli.client import ApiClient

    settings = Settings()
    return ApiClient(api_url or settings.api_url, api_key or settings.api_key)


def _fmt(values: list[float]) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.3g}"
    return f"{statistics.fmean(values):.3g} ± {statistics.stdev(values):.2g}"


def summary_table(jobs: list[dict[str, Any]]) -> Table:
    """Per (env, method): job outcomes and mean ± std across seeds of the run summaries."""
    table = Table(title="summary (mean ± std across seeds)")
    for col in ("env", "method", "jobs", "finished", "failed", "adapt return", "adapt violations", "eval return", "eval violations"):
        table.add_column(col)
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for job in jobs:
        groups.setdefault((job["env"], job["method"]), []).append(job)
    for (env, method), items in sorted(groups.items()):
        summaries = [j.get("summary") or {} for j in items if j["status"] == "finished"]

        def pick(phase: str, key: str) -> list[float]:
            return [s.get(phase, {}).get(key) for s in summaries if isinstance(s.get(phase), dict)]

        table.add_row(
            env,
            method,
            str(len(items)),
            str(sum(j["status"] == "finished" for j in items)),
            str(sum(j["status"] == "failed" for j in items)),
            _fmt(pick("adapt", "return")),
            _fmt(pick("adapt", "violation_rate")),
            _fmt(pick("eval", "return")),
            _fmt(pick("eval", "violation_rate")),
        )
    return table


def wait_for(client: Any, experiment_id: str, poll: float = 0.5, timeout: float | None = None) -> dict[str, Any]:
    """Per-method progress bars until every job has ended; returns the final experiment.

    Follows the experiment's server-sent events (``/experiments/{id}/events?until=done``):
    each event redraws the bars (at most every ``poll`` seconds) and the stream's
    ``done`` event ends the wait.  A dropped connection resumes from the last event id.
    A server without the stream is polled instead.
    """
    import httpx

    from service.cli.sse_client import follow

    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[status]}"), TimeElapsedColumn())
    bars: dict[tuple[str, str], Any] = {}
    start = time.monotonic()
    with Progress(*columns, console=console) as progress:

        def draw() -> dict[str, Any]:
            exp = client.experiment(experiment_id)
            for m in exp.get("methods") or []:
                key = (m["env"], m["method"])
                p = m["progress"]
                if key not in bars:
                    bars[key] = progress.add_task(f"{m['method']} on {m['env']}", total=1000, status="")
                c = p["counts"]
                status = f"{c['finished']}/{p['total']} done, {c['running']} running, {c['failed']} failed"
                progress.update(bars[key], completed=int(1000 * p["fraction"]), status=status)
            return exp

        exp = draw()
        if exp["progress"]["status"] in ("finished", "failed", "cancelled"):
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
            if exp["progress"]["status"] in ("finished", "failed", "cancelled"):
                return exp
            if timeout is not None and time.monotonic() - start > timeout:
                raise TimeoutError(f"experiment {experiment_id} still {exp['progress']['status']} after {timeout}s")
            time.sleep(max(poll, 1.0))


@app.command()
def submit(
    spec: Annotated[Path, typer.Argument(help="experiment spec (YAML)", exists=True, dir_okay=False)],
    wait: Annotated[bool, typer.Option("--wait", help="follow progress and print a summary")] = False,
    api_url: Annotated[str | None, typer.Option(help="API base URL (CASRL_API_URL)")] = None,
    api_key: Annotated[str | None, typer.Option(help="API key (CASRL_API_KEY)")] = None,
    idempotency_key: Annotated[str | None, typer.Option(help="resubmitting with the same key creates nothing new")] = None,
    timeout: Annotated[float | None, typer.Option(help="give up waiting after this many seconds")] = None,
) -> None:
    """Submit an experiment; with --wait, show per-method progress and a summary table."""
    import yaml
    from pydantic import ValidationError

    from service.cli.client import ApiError
    from service.experiments.spec import load_spec_file

    try:
        load_spec_file(spec)  # fail fast, before the network
    except (ValidationError, ValueError) as exc:
        console.print(f"[red]invalid spec {spec}:[/red] {exc}")
        raise typer.Exit(2) from exc
    client = _client(api_url, api_key)
    try:
        exp = client.submit(yaml.safe_load(spec.read_text()), idempotency_key)
    except ApiError as exc:
        console.print(f"[red]submission refused:[/red] {exc}")
        raise typer.Exit(1) from exc
    console.print(f"experiment [bold]{exp['id']}[/bold]: {exp['job_count']} jobs" + ("" if exp.get("created", True) else " (already submitted)"))
    for w in exp.get("warnings") or []:
        console.print(f"[yellow]warning:[/yellow] {w}")
    print(exp["id"], flush=True)
    if not wait:
        return
    final = wait_for(client, exp["id"], timeout=timeout)
    jobs = client.jobs(exp["id"])
    Console().print(summary_table(jobs))
    base = client.http.base_url
    console.print(f"status: {final['progress']['status']}")
    console.print(f"results: {base}/#/experiments/{exp['id']} (dashboard), {base}/experiments/{exp['id']}/summary, "
                  f"casrl report {exp['id']} --out DIR (figures)")
    settings = Settings()
    console.print(f"database: {settings.resolved_database_url}  artifacts: {settings.resolved_artifact_url}/jobs/")
    if final["progress"]["status"] != "finished":
        raise typer.Exit(1)


@app.command()
def status(
    experiment_id: Annotated[str | None, typer.Argument(help="an experiment id; omit to list recent ones")] = None,
    api_url: Annotated[str | None, typer.Option(help="API base URL (CASRL_API_URL)")] = None,
    api_key: Annotated[str | None, typer.Option(help="API key (CASRL_API_KEY)")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the raw JSON")] = False,
) -> None:
    """Show one experiment (per-method progress, jobs) or list recent experiments."""
    client = _client(api_url, api_key)
    out = Console()
    if experiment_id is None:
        page = client.experiments()
        if as_json:
            print(json.dumps(page))
            return
        table = Table(title=f"experiments ({page['total']})")
        table.add_column("id", no_wrap=True)
        for col in ("name", "created", "jobs", "status", "progress"):
            table.add_column(col)
        for e in page["items"]:
            p = e["progress"]
            table.add_row(e["id"], e["name"], e["created_at"][:19], str(e["job_count"]), p["status"], f"{p['fraction']:.0%}")
        out.print(table)
        return
    exp = client.experiment(experiment_id)
    jobs = client.jobs(experiment_id)
    if as_json:
        print(json.dumps({"experiment": exp, "jobs": jobs}))
        return
    p = exp["progress"]
    out.print(f"[bold]{exp['id']}[/bold] {exp['name']}: {p['status']}, {p['fraction']:.0%} done, counts {p['counts']}")
    table = Table()
    table.add_column("job", no_wrap=True)
    for col in ("env", "method", "seed", "status", "attempt", "episodes", "heartbeat", "error"):
        table.add_column(col)
    for j in jobs:
        episodes = f"{j['episodes_done']}/{j['episodes_total']}" if j.get("episodes_total") else str(j["episodes_done"])
        table.add_row(j["id"], j["env"], j["method"], str(j["seed"]), j["status"], str(j["attempt"]), episodes,
                      (j.get("heartbeat_at") or "")[11:19], (j.get("error") or "")[:60])
    out.print(table)
    if any(j["status"] == "finished" for j in jobs):
        out.print(summary_table(jobs))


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


def _store_client(database_url: str | None) -> Any:
    """An API client over an in-process app on the store itself: a report needs no server.

    The app's start-up (which also announces the deployment in Redis) is not run: the
    results routes need only the database, migrated here.
    """
    from fastapi.testclient import TestClient

    from service.api.app import create_app
    from service.cli.client import ApiClient
    from service.core.db import Database, migrate

    settings = _settings(database_url=database_url, api_reaper=False)
    migrate(Database.from_url(settings.resolved_database_url).engine)
    client = ApiClient.__new__(ApiClient)
    client.http = TestClient(create_app(settings, reaper=False), base_url="http://store")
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
) -> None:
    """Save an experiment's figures (curves, heatmaps, model error), its summary and its claims table in a folder."""
    from service.cli.client import ApiError

    experiment_id = _experiment_ref(experiment)
    client = _store_client(database_url) if store else _client(api_url, api_key)
    try:
        written = save_report(client, experiment_id, out, [f.strip() for f in formats.split(",") if f.strip()])
    except ApiError as exc:
        console.print(f"[red]report failed:[/red] {exc}")
        raise typer.Exit(1) from exc
    for path in written:
        print(path)
    console.print(f"{len(written)} files in {out}")


#: (file stem, endpoint, query) of every figure a report holds
REPORT_FIGURES: tuple[tuple[str, str, dict[str, str]], ...] = (
    ("curves-adapt", "curves", {"metric": "return,violation_rate", "phase": "adapt"}),
    ("curves-model-error", "curves", {"metric": "mse_safe,mse_unsafe", "phase": "adapt"}),
    ("heatmap-return", "heatmap", {"metric": "return"}),
    ("heatmap-violation_rate", "heatmap", {"metric": "violation_rate"}),
    ("model-error", "model-error", {}),
)


def save_report(client: Any, experiment_id: str, out: Path, formats: list[str]) -> list[Path]:
    """Fetches each figure in each format, the summary, curves and claims as JSON and the claims
    table as markdown; returns the files written."""
    from service.cli.client import ApiError

    out.mkdir(parents=True, exist_ok=True)
    client.experiment(experiment_id)  # a clear 404 before anything is written
    written: list[Path] = []
    for name, endpoint in (("summary", "summary"), ("curves", "curves"), ("model-error", "model-error"), ("claims", "claims")):
        path = out / f"{name}.json"
        path.write_text(json.dumps(client._json(client.http.get(f"/experiments/{experiment_id}/{endpoint}")), indent=2))
        written.append(path)
    response = client.http.get(f"/experiments/{experiment_id}/claims.md")
    if response.status_code >= 400:
        client._json(response)  # raises ApiError with the server's message
    path = out / "claims.md"
    path.write_text(response.text)
    written.append(path)
    for stem, endpoint, query in REPORT_FIGURES:
        for fmt in formats:
            response = client.http.get(f"/experiments/{experiment_id}/{endpoint}.{fmt}", params=query, timeout=120)
            if response.status_code == 422:  # e.g. no grid: that figure does not exist for this experiment
                console.print(f"[yellow]skipped {stem}.{fmt}:[/yellow] {response.json().get('detail')}")
                continue
            if response.status_code >= 400:
                raise ApiError(response.status_code, response.json() if response.headers.get("content-type", "").startswith("application/json") else response.text)
            path = out / f"{stem}.{fmt}"
            path.write_bytes(response.content)
            written.append(path)
    return written


def _store(database_url: str | None, artifact_url: str | None) -> tuple[Any, Any]:
    """The database (migrated) and the artifact store the settings name, or the ones given."""
    from service.core.artifacts import open_store
    from service.core.db import Database, migrate

    settings = _settings(database_url=database_url, artifact_url=artifact_url)
    db = Database.from_url(settings.resolved_database_url)
    migrate(db.engine)
    return db, open_store(settings.resolved_artifact_url, settings.artifact_options)


@app.command("export")
def export_cmd(
    experiment_id: Annotated[str, typer.Argument(help="an experiment id")],
    out: Annotated[Path, typer.Option("--out", help="the export folder (created; its files are replaced)")],
    checkpoints: Annotated[bool, typer.Option("--checkpoints", help="also the newest checkpoint of every unfinished job")] = False,
    database_url: Annotated[str | None, typer.Option(help="this database instead of DATABASE_URL")] = None,
    artifact_url: Annotated[str | None, typer.Option(help="this artifact store instead of ARTIFACT_URL")] = None,
) -> None:
    """Write everything an experiment's figures and claims are computed from into a folder (reads the store)."""
    from service.results.transfer import export_experiment

    db, artifacts = _store(database_url, artifact_url)
    try:
        manifest = export_experiment(db, experiment_id, out, artifacts, checkpoints=checkpoints)
    except KeyError as exc:
        console.print(f"[red]no experiment {experiment_id} in {db.engine.url.render_as_string(hide_password=True)}[/red]")
        raise typer.Exit(1) from exc
    c = manifest["counts"]
    console.print(f"exported {experiment_id}: {c['jobs']} jobs {c['by_status']}, {c['metric_rows']} metric rows, "
                  f"{c['episode_rows']} episodes, {c['checkpoints']} checkpoints")
    print(out)


@app.command("import")
def import_cmd(
    folder: Annotated[Path, typer.Argument(help="an export folder (casrl export)", exists=True, file_okay=False)],
    database_url: Annotated[str | None, typer.Option(help="this database instead of DATABASE_URL")] = None,
    artifact_url: Annotated[str | None, typer.Option(help="this artifact store instead of ARTIFACT_URL")] = None,
) -> None:
    """Load an export into the store (SQLite or PostgreSQL); importing again changes nothing."""
    from service.results.transfer import ExportError, import_export

    db, artifacts = _store(database_url, artifact_url)
    try:
        result = import_export(db, folder, artifacts)
    except ExportError as exc:
        console.print(f"[red]import refused:[/red] {exc}")
        raise typer.Exit(1) from exc
    console.print(
        f"imported {result.experiment_id} ({'new' if result.created else 'already here'}): {result.jobs_added} jobs added, "
        f"{result.jobs_updated} updated, {result.metric_rows_added} metric rows, {result.episode_rows_added} episodes, "
        f"{result.checkpoints_added} checkpoints"
    )
    for note in result.notes:
        console.print(f"[yellow]note:[/yellow] {note}")
    console.print(f"next: casrl report {result.experiment_id} --store --out DIR")
    print(result.experiment_id)


@app.command()
def up(
    workers: Annotated[int, typer.Option(min=0, max=64, help="worker processes")] = 1,
    port: Annotated[int, typer.Option(help="API port")] = 8000,
    data_dir: Annotated[Path | None, typer.Option(help="local state (default ./casrl-data)")] = None,
    submit_spec: Annotated[
        Path | None,
        typer.Option("--submit", exists=True, dir_okay=False, help="submit this spec, wait for it, print a summary, stop"),
    ] = None,
) -> None:
    """Redis (or an embedded one), the API and N workers, all local; Ctrl-C stops everything."""
    from service.cli.stack import up as run_stack

    _logging()
    then = None
    if submit_spec is not None:
        then = lambda api_url: _submit_and_wait(submit_spec, api_url, settings)  # noqa: E731
    settings = _settings(data_dir=data_dir)
    raise typer.Exit(run_stack(settings, workers=workers, port=port, then=then))


def _submit_and_wait(spec: Path, api_url: str, settings: Settings) -> int:
    """``casrl up --submit``: the one-line demo from a fresh clone."""
    import yaml

    from service.cli.client import ApiClient

    client = ApiClient(api_url, Settings().api_key)
    exp = client.submit(yaml.safe_load(spec.read_text()))
    console.print(f"experiment [bold]{exp['id']}[/bold]: {exp['job_count']} jobs")
    final = wait_for(client, exp["id"])
    Console().print(summary_table(client.jobs(exp["id"])))
    console.print(f"status: {final['progress']['status']}")
    console.print(f"results: database {settings.resolved_database_url}, checkpoints {settings.resolved_artifact_url}/jobs/")
    console.print(f"metrics per job: {api_url}/jobs/<job id>/metrics (while the stack runs: casrl up)")
    return 0 if final["progress"]["status"] == "finished" else 1


def _mount_library_commands() -> None:
    try:
        from casrl.cli import train
    except ImportError:  # the library's CLI is optional for the service commands
        return
    app.command("train")(train)


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    first = next((a for a in args if not a.startswith("-")), None)
    if first not in SERVICE_COMMANDS:
        _mount_library_commands()
    app(args=args, prog_name="casrl")

