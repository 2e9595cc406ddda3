"""``casrl promote``: queued jobs to the head of their queue, in the order given."""

from __future__ import annotations

from typing import Annotated, Any

import typer

from service.cli.app import api_client, app, console


def select_queued(jobs: list[dict[str, Any]], methods: list[str], seeds: list[int]) -> list[dict[str, Any]]:
    """An experiment's queued jobs that match the filters, seed-major in the experiment's method order.

    That is the order the experiment queues its jobs in, so promoting a selection keeps
    its relative order at the head of the queue.
    """
    order: dict[str, int] = {}
    for j in jobs:
        order.setdefault(j["method"], len(order))
    picked = [
        j for j in jobs
        if j["status"] == "queued" and (not methods or j["method"] in methods) and (not seeds or j["seed"] in seeds)
    ]
    return sorted(picked, key=lambda j: (j["seed"], order[j["method"]], j["env"]))


@app.command()
def promote(
    job_ids: Annotated[list[str] | None, typer.Argument(help="job ids, first to run first")] = None,
    experiment: Annotated[str | None, typer.Option("--experiment", "-e", help="select this experiment's queued jobs")] = None,
    method: Annotated[list[str] | None, typer.Option("--method", "-m", help="only these methods (repeatable)")] = None,
    seed: Annotated[list[int] | None, typer.Option("--seed", "-s", help="only these seeds (repeatable)")] = None,
    api_url: Annotated[str | None, typer.Option(help="API base URL (CASRL_API_URL)")] = None,
    api_key: Annotated[str | None, typer.Option(help="API key (CASRL_API_KEY)")] = None,
) -> None:
    """Run these queued jobs next: they move to the head of their queue, first given first.

    For example, before a stop, run the seed's cheap baselines ahead of the next long job:
    ``casrl promote -e EXP -m pets -m maml -s 1``.
    """
    from service.cli.client import ApiError

    client = api_client(api_url, api_key)
    ids = list(job_ids or [])
    if experiment is not None:
        ids += [j["id"] for j in select_queued(client.jobs(experiment), method or [], seed or [])]
    elif method or seed:
        console.print("[red]--method and --seed select within an experiment: give --experiment[/red]")
        raise typer.Exit(2)
    if not ids:
        console.print("no queued job matches: nothing to promote")
        raise typer.Exit(1)
    failed = 0
    for job_id in reversed(ids):  # each goes on the head: the first given ends up first
        try:
            out = client.promote(job_id)
        except ApiError as exc:
            console.print(f"[yellow]{job_id}: not promoted[/yellow] ({exc})")
            failed += 1
            continue
        console.print(f"{out['id']}: at the head of {out['queue']}")
    if failed:
        raise typer.Exit(1)
