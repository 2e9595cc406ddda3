"""The ``casrl`` command: the library's ``train`` plus the service's commands.

One module per idea: ``app`` (the Typer app, console, quiet logging and ``-v``),
``services`` (``serve``, ``worker``, ``up``), ``experiments`` (``submit``, ``status``),
``reports`` (``report``), ``transfer`` (``export``, ``import``), ``jobs`` (``promote``, ``cancel``), ``tables`` and
``progress`` (what they print), ``client`` and ``sse_client`` (the HTTP API, the only
way in), ``stack`` (the supervisor behind ``casrl up``).

``train`` comes from ``casrl.cli`` and is mounted only when it can be asked for
(``train`` itself, or help): the worker parent must start without importing more than
it needs, and never initialises CUDA.  Only the CLI imports ``workers``.
"""

from __future__ import annotations

import sys

from service.cli import services, experiments, jobs, reports, transfer  # noqa: F401, I001 - they register their commands, in help order
from service.cli.app import app

SERVICE_COMMANDS = {"serve", "worker", "submit", "status", "promote", "cancel", "up", "report", "export", "import"}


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
