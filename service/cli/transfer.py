"""``casrl export`` and ``casrl import``: an experiment as a folder, read from and into the store."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from service.cli.app import app, console, settings_from


def open_store_of(settings: Any) -> tuple[Any, Any]:
    """The database (migrated) and the artifact store ``settings`` name."""
    from service.core.artifacts import open_store
    from service.core.db import Database, migrate

    db = Database.from_url(settings.resolved_database_url)
    migrate(db.engine)
    return db, open_store(settings.resolved_artifact_url, settings.artifact_options)


def _store(database_url: str | None, artifact_url: str | None) -> tuple[Any, Any]:
    """The database (migrated) and the artifact store the settings name, or the ones given."""
    return open_store_of(settings_from(database_url=database_url, artifact_url=artifact_url))


@app.command("export")
def export_cmd(
    experiment_id: Annotated[str, typer.Argument(help="an experiment id")],
    out: Annotated[Path, typer.Option("--out", help="the export folder (created; its files are replaced)")],
    checkpoints: Annotated[bool, typer.Option("--checkpoints", help="also the newest checkpoint of every unfinished job")] = False,
    database_url: Annotated[str | None, typer.Option(help="this database instead of DATABASE_URL")] = None,
    artifact_url: Annotated[str | None, typer.Option(help="this artifact store instead of ARTIFACT_URL")] = None,
    follow: Annotated[bool, typer.Option("--follow", help="keep the folder current: export again every --every seconds "
                                         "until no job is queued or running")] = False,
    every: Annotated[float, typer.Option(min=0.1, help="seconds between exports with --follow")] = 60.0,
    exec_cmd: Annotated[str | None, typer.Option("--exec", help="with --follow, a shell command run after every export "
                                                 "in which more jobs had finished (CASRL_EXPORT_FINISHED holds the count)")] = None,
) -> None:
    """Write everything an experiment's figures and claims are computed from into a folder (reads the store).

    With ``--follow`` the folder follows a running study, so a machine lost mid-study loses at most the
    jobs that had not finished: ``--exec`` can commit the folder each time a job finishes.
    """
    import os
    import subprocess
    import time

    from service.core import queries
    from service.core.models import ACTIVE_STATUSES
    from service.results.transfer import export_experiment

    if exec_cmd and not follow:
        console.print("[red]--exec runs after each export of --follow: add --follow[/red]")
        raise typer.Exit(2)
    db, artifacts = _store(database_url, artifact_url)
    finished_before, exported_at_seq = 0, -1
    while True:
        with db.read() as session:
            seq = queries.event_seq(session, experiment_id)
        if seq == exported_at_seq:  # no event since the last export (jobs waiting in a queue): nothing to write
            time.sleep(every)
            continue
        try:
            manifest = export_experiment(db, experiment_id, out, artifacts, checkpoints=checkpoints)
        except KeyError as exc:
            console.print(f"[red]no experiment {experiment_id} in {db.engine.url.render_as_string(hide_password=True)}[/red]")
            raise typer.Exit(1) from exc
        exported_at_seq = seq if seq is not None else -1
        c = manifest["counts"]
        console.print(f"exported {experiment_id}: {c['jobs']} jobs {c['by_status']}, {c['metric_rows']} metric rows, "
                      f"{c['episode_rows']} episodes, {c['checkpoints']} checkpoints")
        finished = c["by_status"].get("finished", 0)
        if exec_cmd and finished > finished_before:
            done = subprocess.run(exec_cmd, shell=True, env={**os.environ, "CASRL_EXPORT_FINISHED": str(finished)})
            if done.returncode != 0:
                console.print(f"[yellow]--exec exited {done.returncode}; following on[/yellow]")
        finished_before = max(finished_before, finished)
        if not follow or not any(c["by_status"].get(status, 0) for status in ACTIVE_STATUSES):
            break
        time.sleep(every)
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
        f"{result.checkpoints_added} checkpoints" + (f" ({len(result.checkpoints_refused)} refused)" if result.checkpoints_refused else "")
    )
    for note in result.notes:
        console.print(f"[yellow]note:[/yellow] {note}")
    console.print(f"next: casrl report {result.experiment_id} --store --out DIR")
    print(result.experiment_id)
