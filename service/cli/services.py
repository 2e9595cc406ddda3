"""The processes: ``casrl serve`` (the API), ``casrl worker`` and ``casrl up`` (all of them, locally)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from service.cli.app import app, configure_logging, console, out_console, settings_from, verbose
from service.core.settings import Settings


@app.command()
def serve(
    host: Annotated[str | None, typer.Option(help="bind address (127.0.0.1 unless API keys are set)")] = None,
    port: Annotated[int | None, typer.Option(help="port")] = None,
) -> None:
    """Run the HTTP API (uvicorn)."""
    from service.api.server import serve as run_server

    configure_logging()
    run_server(settings_from(), host, port, access_log=verbose())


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

    configure_logging()
    settings = settings_from(worker_threads=threads)
    qs = [q.strip() for q in queues.split(",") if q.strip()] if queues else None
    try:
        start_worker(settings, qs, burst=burst, name=name, reaper=reaper, max_jobs=max_jobs)
    except ForeignStore as exc:  # never serve a deployment this worker cannot write for
        console.print(f"[red]casrl worker refuses to start:[/red] {exc}")
        raise typer.Exit(2) from exc


@app.command()
def up(
    workers: Annotated[int, typer.Option(min=0, max=64, help="worker processes")] = 1,
    port: Annotated[int, typer.Option(min=1, max=65535, help="API port (checked before anything starts)")] = 8000,
    data_dir: Annotated[Path | None, typer.Option(help="local state (default ./casrl-data)")] = None,
    submit_spec: Annotated[
        Path | None,
        typer.Option("--submit", exists=True, dir_okay=False, help="submit this spec, wait for it, print a summary, stop"),
    ] = None,
    resume: Annotated[
        list[Path] | None,
        typer.Option(
            "--resume", exists=True, file_okay=False,
            help="an export folder to continue here (repeatable): imported, its spec submitted again before any "
                 "worker starts; several interleave seed by seed",
        ),
    ] = None,
) -> None:
    """Redis (or an embedded one), the API and N workers, all local; Ctrl-C stops everything.

    ``--resume`` continues studies whose store was lost: each export folder is imported into
    this stack's store and its spec submitted again (finished jobs kept, the rest queued from
    their start, or from a checkpoint the export carries), and the queued jobs of all of them
    are put in one order, seed by seed, before the first worker starts.
    """
    from service.api.server import effective_host
    from service.cli.stack import StartError, port_taken
    from service.cli.stack import up as run_stack

    configure_logging()
    then = None
    if submit_spec is not None:
        then = lambda api_url: _submit_and_wait(submit_spec, api_url, settings)  # noqa: E731
    settings = settings_from(data_dir=data_dir)
    prepare = (lambda api_url: _resume(list(resume), api_url, settings)) if resume else None  # noqa: E731
    # before anything starts: a taken port would otherwise surface seconds later as 'api exited with 3'
    host = effective_host(settings)
    taken = port_taken(host, port)
    if taken is not None:
        console.print(f"casrl up: port {port} on {host} is taken ({taken}): another casrl up or server is using it. "
                      f"Stop that one, or start this stack on a free port: casrl up --port {port + 1}", soft_wrap=True)
        raise typer.Exit(1)
    try:
        code = run_stack(settings, workers=workers, port=port, then=then, before_workers=prepare)
    except StartError as exc:
        hint = f"; start on a free port with --port {port + 1}" if "address already in use" in exc.cause.lower() else ""
        console.print(f"casrl up: {exc}{hint}", markup=False, highlight=False, soft_wrap=True)
        raise typer.Exit(1) from exc
    raise typer.Exit(code)


def _resume(folders: list[Path], api_url: str, settings: Settings) -> None:
    """``casrl up --resume``: import each export, submit its spec again, queue them all seed by seed.

    Every check that can refuse a folder runs before its submission, so a refused resume
    leaves no experiment behind: the spec must submit back into the experiment just
    imported (not a new one, as it would when the export's jobs were planned by another
    library version, nor a newer one of the same name already in this store).
    """
    import yaml

    from service.cli.client import ApiClient, ApiError
    from service.cli.experiments import reuse_line
    from service.cli.jobs import promote_all, queued_in_order
    from service.cli.stack import StartError
    from service.cli.transfer import open_store_of
    from service.experiments.resubmit import find_home, keyed_plans
    from service.experiments.spec import ExperimentSpec
    from service.results.transfer import import_export

    db, artifacts = open_store_of(settings)
    client = ApiClient(api_url, settings.api_key)
    resumed: list[tuple[str, Path]] = []
    for folder in folders:
        try:
            imported = import_export(db, folder, artifacts)
            raw = yaml.safe_load((folder / "spec.yaml").read_text())
            spec = ExperimentSpec.model_validate(raw)
            with db.read() as session:
                home = find_home(session, spec.name, [key for _run, key in keyed_plans(spec)])
            exp = client.submit(raw) if home is not None and home.id == imported.experiment_id else None
        except Exception as exc:  # noqa: BLE001 - any failure here is one line, and the stack stops before a worker starts
            message = str(exc) if isinstance(exc, ApiError) else f"{type(exc).__name__}: {exc}"
            raise StartError(f"--resume {folder}: refused", message) from exc
        if exp is None:  # the submission would go elsewhere: refused before it was made
            where = "a new experiment" if home is None else f"{home.id}, a newer experiment of that name in this store"
            raise StartError(f"--resume {folder}: refused", f"its spec would resume {where}, not the exported "
                             f"{imported.experiment_id}" + (" (its jobs were planned by another library version: run "
                             "keys differ; resume it from a checkout of the commit that ran it)" if home is None else ""))
        console.print(f"casrl up: resumed {exp['id']} from {folder}: {reuse_line(exp)}", soft_wrap=True, markup=False,
                      highlight=False)
        resumed.append((exp["id"], folder))
    try:
        ids = queued_in_order(client, [e for e, _ in resumed], [], [])
        refused = [j for j, res in promote_all(client, ids).items() if isinstance(res, ApiError)]
    except Exception as exc:  # noqa: BLE001 - as above
        raise StartError("--resume: the queued jobs could not be ordered", f"{type(exc).__name__}: {exc}") from exc
    if refused:
        console.print(f"[yellow]casrl up: {len(refused)} queued jobs could not be ordered[/yellow] ({', '.join(refused)})")
    console.print(f"casrl up: {len(ids)} queued jobs, seed by seed. Keep each folder current while they run:", soft_wrap=True)
    env = _data_dir_env(settings)
    for exp_id, folder in resumed:
        console.print(f"  {env}casrl export {exp_id} --out {folder} --follow", soft_wrap=True, markup=False, highlight=False)


def _data_dir_env(settings: Settings) -> str:
    """``CASRL_DATA_DIR=... `` when the stack's data dir is not the default, so a printed command reads this store."""
    return f"CASRL_DATA_DIR={settings.data_dir} " if settings.data_dir != Settings().data_dir else ""


def _submit_and_wait(spec: Path, api_url: str, settings: Settings) -> int:
    """``casrl up --submit``: the one-line demo from a fresh clone."""
    import yaml

    from service.cli.client import ApiClient
    from service.cli.progress import wait_for
    from service.cli.tables import summary_table

    client = ApiClient(api_url, Settings().api_key)
    exp: dict[str, Any] = client.submit(yaml.safe_load(spec.read_text()))
    exp_id = exp["id"]
    console.print(f"experiment [bold]{exp_id}[/bold]: {exp['job_count']} jobs")
    final = wait_for(client, exp_id)
    out_console().print(summary_table(client.result(exp_id, "summary")))
    console.print(f"status: {final['progress']['status']}")
    console.print(f"results: database {settings.resolved_database_url}, checkpoints {settings.resolved_artifact_url}/jobs/")
    own = settings.data_dir != Settings().data_dir
    env = _data_dir_env(settings)
    # the commands as they must be typed again: this stack's data dir and, off the default port, its port and URL
    default_url = Settings().api_url.rstrip("/")
    port = api_url.rsplit(":", 1)[-1]
    again = "casrl up" + (f" --data-dir {settings.data_dir}" if own else "") + ("" if api_url == default_url else f" --port {port}")
    status_cmd = f"casrl status {exp_id}" + ("" if api_url == default_url else f" --api-url {api_url}")
    console.print(
        f"look at it again: {env}casrl report {exp_id} --store --out report (figures, summary, claims; no server needed);\n"
        f"  with the stack up ({again}): {status_cmd}, "
        f"{api_url}/#/experiments/{exp_id} (dashboard), {api_url}/experiments/{exp_id}/summary"
    )
    return 0 if final["progress"]["status"] == "finished" else 1
