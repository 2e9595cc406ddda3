"""``casrl train``: one run from the command line, with a progress bar.

The service's CLI mounts this command next to ``serve``/``worker``/``submit``; the
library itself never imports the service.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from casrl.checkpoint import DirectoryCheckpointStore
from casrl.config import parse_set
from casrl.sinks import JsonlSink

app = typer.Typer(help="Context-Aware Safe RL", no_args_is_help=True, add_completion=False)

#: ``casrl train``'s torch threads unless ``--threads`` says otherwise.  One thread cannot
#: oversubscribe: with torch's default (a thread per core) on 2 cores with another job
#: running, the smoke run took 7 min 17 s, and 14.3 s with one thread (the README's
#: example spec also gives its jobs one thread each).
DEFAULT_THREADS = 1


@app.callback()
def _group() -> None:
    """Context-Aware Safe RL: library commands."""


@app.command()
def train(
    env: Annotated[str, typer.Option(help="environment: cartpole | feeding")] = "cartpole",
    method: Annotated[str, typer.Option(help="method name (see the method registry)")] = "casrl",
    seed: Annotated[int, typer.Option(help="random seed")] = 0,
    episodes: Annotated[int | None, typer.Option(help="adaptive episodes (default: the preset's)")] = None,
    out: Annotated[Path, typer.Option(help="output directory: metrics.jsonl and checkpoints/")] = Path("runs/default"),
    preset: Annotated[str, typer.Option(help="smoke | paper | study")] = "smoke",
    set_: Annotated[list[str] | None, typer.Option("--set", help="config override key=value (repeatable)")] = None,
    device: Annotated[str, typer.Option(help="cpu | cuda | cuda:N | auto")] = "cpu",
    threads: Annotated[int, typer.Option(
        min=1, max=256,
        help="torch intra-op threads. 1 by default: on a machine whose other cores are busy, torch's own default "
        "(one thread per core) oversubscribes them and a smoke run takes minutes instead of seconds; "
        "raise it on an idle machine",
    )] = DEFAULT_THREADS,
    resume: Annotated[bool, typer.Option(help="resume from the latest checkpoint in OUT")] = True,
) -> None:
    """Pretrain, adapt and evaluate one method on one environment."""
    from pydantic import ValidationError

    from casrl import RunSpec, run
    from casrl.run import build_schedule, resolve_config

    console = Console(stderr=True)
    try:
        spec = RunSpec(
            env=env, method=method, seed=seed, episodes=episodes, preset=preset,
            overrides=parse_set(set_ or []), device=device, threads=threads,
        )
        cfg = resolve_config(spec)
    except (ValidationError, ValueError) as exc:
        console.print(f"[red]invalid run:[/red] {exc}")
        raise typer.Exit(2) from exc
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps({"spec": spec.model_dump(), "config": cfg.model_dump()}, indent=2))
    from casrl.registry import method_class

    total = len(build_schedule(cfg, env, seed, method_class(method).pretrains))
    columns = (
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("{task.fields[status]}"), TimeElapsedColumn(), TimeRemainingColumn(),
    )
    with Progress(*columns, console=console) as progress:
        bar = progress.add_task(f"{method} on {env}", total=total, status="")

        def on_episode(record: dict, done: int, total: int) -> None:
            m = record["metrics"]
            status = f"{record['phase']} ep {record['episode']}: return {m['return']:.1f}, viol {m['violation_rate']:.0%}"
            progress.update(bar, completed=done, status=status)

        summary = run(
            spec, JsonlSink(out / "metrics.jsonl"), DirectoryCheckpointStore(out / "checkpoints"),
            resume=resume, on_episode=on_episode,
        )
    console.print_json(json.dumps(summary))
    console.print(f"metrics: {out / 'metrics.jsonl'}  checkpoints: {out / 'checkpoints'}")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
