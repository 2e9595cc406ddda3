"""``casrl promote`` and ``casrl cancel``: which queued jobs run next, and which do not run at all."""

from __future__ import annotations

from typing import Annotated, Any

import typer

from service.cli.app import api_client, app, console


def queue_order(spec: dict[str, Any]) -> dict[tuple[str, str, int], int]:
    """(env, method, seed) -> its place in the order the experiment queued its jobs (``ExperimentSpec.expand``)."""
    from service.experiments.spec import ExperimentSpec

    return {(r.env, r.method, r.seed): i for i, r in enumerate(ExperimentSpec.model_validate(spec).expand())}


def select_queued(
    jobs: list[dict[str, Any]], order: dict[tuple[str, str, int], int], methods: list[str], seeds: list[int]
) -> list[dict[str, Any]]:
    """An experiment's queued jobs that match the filters, in the order the experiment queued them.

    Promoting a selection then keeps the experiment's own order (seed-major) at the head of
    the queue, whatever order the API lists the jobs in.
    """
    picked = [
        j for j in jobs
        if j["status"] == "queued" and (not methods or j["method"] in methods) and (not seeds or j["seed"] in seeds)
    ]
    return sorted(picked, key=lambda j: order.get((j["env"], j["method"], j["seed"]), len(order)))


def queued_in_order(client: Any, experiments: list[str], methods: list[str], seeds: list[int]) -> list[str]:
    """The experiments' queued jobs (of those methods and seeds) in the order they should run.

    One experiment: its own queue order.  Several (a variant and its base at the same seeds):
    seed by seed, at each seed the experiments in the order given, each in its own order, so
    a study stopped part-way holds complete pairs.
    """
    picked: list[tuple[tuple[int, ...], str]] = []
    unique = list(dict.fromkeys(experiments))
    for i, exp_id in enumerate(unique):
        order = queue_order(client.experiment(exp_id)["spec"])
        for place, j in enumerate(select_queued(client.jobs(exp_id), order, methods, seeds)):
            picked.append(((place,) if len(unique) == 1 else (int(j["seed"]), i, place), j["id"]))
    return [job_id for _key, job_id in sorted(picked)]


def promote_all(client: Any, ids: list[str]) -> dict[str, Any]:
    """Moves ``ids`` to the head of their queues, the first given first: job id -> the API's answer or its ApiError."""
    from service.cli.client import ApiError

    outcome: dict[str, Any] = {}
    for job_id in reversed(ids):  # each goes on the head: the first given ends up first
        try:
            outcome[job_id] = client.promote(job_id)
        except ApiError as exc:
            outcome[job_id] = exc
    return outcome


@app.command()
def promote(
    job_ids: Annotated[list[str] | None, typer.Argument(help="job ids, first to run first")] = None,
    experiment: Annotated[
        list[str] | None,
        typer.Option("--experiment", "-e", help="select this experiment's queued jobs (repeatable: paired experiments, seed by seed)"),
    ] = None,
    method: Annotated[list[str] | None, typer.Option("--method", "-m", help="only these methods (repeatable)")] = None,
    seed: Annotated[list[int] | None, typer.Option("--seed", "-s", help="only these seeds (repeatable)")] = None,
    api_url: Annotated[str | None, typer.Option(help="API base URL (CASRL_API_URL)")] = None,
    api_key: Annotated[str | None, typer.Option(help="API key (CASRL_API_KEY)")] = None,
) -> None:
    """Run these queued jobs next: they move to the head of their queue, first given first.

    For example, before a stop, run the seed's cheap baselines ahead of the next long job:
    ``casrl promote -e EXP -m pets -m maml -s 1``.  Several ``-e`` interleave paired
    experiments (a variant and its base at the same seeds) seed by seed: at each seed every
    experiment's selected jobs in its own queue order, the experiments in the order given,
    so a study stopped part-way holds complete pairs (``casrl promote -e VARIANT -e BASE``).
    """
    from service.cli.client import ApiError

    client = api_client(api_url, api_key)
    ids = list(job_ids or [])
    if experiment:
        ids += queued_in_order(client, experiment, method or [], seed or [])
    elif method or seed:
        console.print("[red]--method and --seed select within an experiment: give --experiment[/red]")
        raise typer.Exit(2)
    elif not ids:
        console.print("[red]give job ids, or --experiment to select queued jobs[/red]")
        raise typer.Exit(2)
    ids = list(dict.fromkeys(ids))  # an id given and also selected moves once
    if not ids:
        console.print("no queued job matches: nothing to promote")
        raise typer.Exit(1)
    outcome = promote_all(client, ids)
    for job_id in ids:  # reported in the order they will run
        res = outcome[job_id]
        if isinstance(res, ApiError):
            console.print(f"[yellow]{job_id}: not promoted[/yellow] ({res})")
        else:
            console.print(f"{job_id}: at the head of {res['queue']}")
    if any(isinstance(res, ApiError) for res in outcome.values()):
        raise typer.Exit(1)


@app.command()
def cancel(
    experiment_id: Annotated[str, typer.Argument(help="an experiment id")],
    keep_running: Annotated[
        bool, typer.Option("--keep-running", help="cancel only the queued jobs; running ones finish (a drain)")
    ] = False,
    api_url: Annotated[str | None, typer.Option(help="API base URL (CASRL_API_URL)")] = None,
    api_key: Annotated[str | None, typer.Option(help="API key (CASRL_API_KEY)")] = None,
) -> None:
    """Cancel an experiment's jobs; they keep what they wrote, and submitting the spec again resumes them.

    ``--keep-running`` is the drain before a stop: nothing new starts, so no job is left
    half-done at the stop (a half-done job restarts from episode 0 on another machine
    unless its checkpoint travels), and the running ones finish.
    """
    out = api_client(api_url, api_key).cancel(experiment_id, keep_running)
    console.print(f"{out['id']}: {out['cancelled']} queued jobs cancelled, {out['stopping']} running jobs stopping"
                  + ("; the running ones finish" if keep_running else ""))
