"""``casrl submit`` and ``casrl status``: experiments through the API."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from service.cli.app import api_client, app, console, out_console
from service.core.settings import Settings

#: the order ``reuse`` counts are printed in
REUSE = ("kept", "resumed", "added", "in_flight", "adopted")


def reuse_line(exp: dict[str, Any]) -> str:
    """What a (re)submission did with earlier work: ``kept 2 (finished), resumed 1, added 0``."""
    reuse = exp.get("reuse") or {}
    labels = {"kept": "kept {} (finished)", "resumed": "resumed {} (from their checkpoints, else from the start)", "added": "added {}",
              "in_flight": "{} still queued or running", "adopted": "adopted {} (finished elsewhere)"}
    parts = [labels[k].format(reuse[k]) for k in REUSE if k in reuse and (reuse[k] or k == "added")]
    parts += [f"{k} {v}" for k, v in reuse.items() if k not in REUSE]
    return ", ".join(parts)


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
    from service.cli.progress import wait_for
    from service.cli.tables import summary_table
    from service.experiments.spec import load_spec_file

    try:
        load_spec_file(spec)  # fail fast, before the network
    except (ValidationError, ValueError) as exc:
        console.print(f"[red]invalid spec {spec}:[/red] {exc}")
        raise typer.Exit(2) from exc
    client = api_client(api_url, api_key)
    try:
        exp = client.submit(yaml.safe_load(spec.read_text()), idempotency_key)
    except ApiError as exc:
        console.print(f"[red]submission refused:[/red] {exc}")
        raise typer.Exit(1) from exc
    reuse = reuse_line(exp)
    if exp.get("created", True) is False and not reuse:
        reuse = "the same Idempotency-Key: nothing new"
    console.print(f"experiment [bold]{exp['id']}[/bold]: {exp['job_count']} jobs" + (f"; {reuse}" if reuse else ""))
    for w in exp.get("warnings") or []:
        console.print(f"[yellow]warning:[/yellow] {w}")
    print(exp["id"], flush=True)
    if not wait:
        return
    final = wait_for(client, exp["id"], timeout=timeout)
    out_console().print(summary_table(client.result(exp["id"], "summary")))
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
    from service.cli.tables import experiments_table, jobs_table, remaining_line, summary_table

    client = api_client(api_url, api_key)
    out = out_console()
    if experiment_id is None:
        page = client.experiments()
        if as_json:
            print(json.dumps(page))
            return
        out.print(experiments_table(page))
        return
    exp = client.experiment(experiment_id)
    jobs = client.jobs(experiment_id)
    if as_json:
        print(json.dumps({"experiment": exp, "jobs": jobs}))
        return
    p = exp["progress"]
    out.print(f"[bold]{exp['id']}[/bold] {exp['name']}: {p['status']}, {p['fraction']:.0%} done, counts {p['counts']}")
    out.print(jobs_table(jobs))
    if any(j["status"] == "finished" for j in jobs):
        out.print(summary_table(client.result(experiment_id, "summary")))
    if p["status"] != "finished":
        out.print(remaining_line(client.result(experiment_id, "cost"), int(client.health().get("workers") or 0)))
