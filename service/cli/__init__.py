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

import httpx

from service.cli import services, experiments, jobs, reports, transfer  # noqa: F401, I001 - they register their commands, in help order
from service.cli.app import app
from service.cli.client import ApiError

SERVICE_COMMANDS = {"serve", "worker", "submit", "status", "promote", "cancel", "up", "report", "export", "import"}


def _mount_library_commands() -> None:
    try:
        from casrl.cli import train
    except ImportError:  # the library's CLI is optional for the service commands
        return
    app.command("train")(train)


def unreachable_message(command: str | None, exc: Exception) -> str:
    """One line for a command that found no API: where it looked, and the three ways on.

    A refused or timed-out connection means nothing serves that URL (the usual case: no
    ``casrl up`` running), which a traceback of the HTTP client's internals does not say.
    """
    try:
        url = exc.request.url  # type: ignore[attr-defined]
        where = f"{url.scheme}://{url.netloc.decode()}"
    except (AttributeError, RuntimeError):  # an error raised without a request
        where = "the API URL"
    name = f"casrl {command}" if command else "casrl"
    cause = str(exc) or type(exc).__name__
    if isinstance(exc, (httpx.ConnectError, httpx.ConnectTimeout)):
        return (f"{name}: no API answers at {where} ({cause}). Start one with `casrl up` (or `casrl serve`), "
                "point --api-url or CASRL_API_URL at a running one, or read the store without a server: "
                "`casrl report ID --store`.")
    return f"{name}: the connection to the API at {where} failed ({type(exc).__name__}: {cause}); is it still running?"


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    first = next((a for a in args if not a.startswith("-")), None)
    if first not in SERVICE_COMMANDS:
        _mount_library_commands()
    try:
        app(args=args, prog_name="casrl")
    except httpx.TransportError as exc:  # every command that talks to the API goes through httpx
        from service.cli.app import console

        console.print(unreachable_message(first, exc), markup=False, highlight=False, soft_wrap=True)
        sys.exit(1)
    except ApiError as exc:  # the API answered with an error a command did not handle (an unknown id): its message
        from service.cli.app import console

        console.print(f"casrl {first}: {exc}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(1)
