"""The ``casrl`` Typer app, its console and logging; the commands register on it.

Logging is quiet by default: the service's own INFO lines, but no alembic start-up
lines, no uvicorn access line per request and no RQ chatter per job.  ``casrl -v``
(or ``CASRL_VERBOSE=1``, which ``casrl up`` hands to its children) brings them back.
"""

from __future__ import annotations

import logging
import os
import sys
from typing import Annotated, Any

import typer
from rich.console import Console

from service.core.settings import Settings

app = typer.Typer(help="casrl: Context-Aware Safe RL, as a library and an experiment service", add_completion=False, no_args_is_help=True)
#: progress, notes and errors (stderr); results go to stdout.  Not a terminal (a log
#: file, a pipe): lines are never wrapped at 80 columns
console = Console(stderr=True) if sys.stderr.isatty() else Console(stderr=True, width=10_000)
#: loggers that say one line per request, per job or per start-up step
NOISY = ("alembic", "httpx", "uvicorn.access", "rq.worker", "rq.queue", "rq.job")
VERBOSE_ENV = "CASRL_VERBOSE"


@app.callback()
def _options(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="also log alembic, uvicorn's access log and RQ")] = False,
) -> None:
    if verbose:
        os.environ[VERBOSE_ENV] = "1"


def verbose() -> bool:
    return os.environ.get(VERBOSE_ENV, "") not in ("", "0")


def configure_logging() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not verbose():
        for name in NOISY:
            logging.getLogger(name).setLevel(logging.WARNING)


def settings_from(**overrides: Any) -> Settings:
    """The settings (environment, ``.env``) with the command's options over them."""
    return Settings(**{k: v for k, v in overrides.items() if v is not None})


def api_client(api_url: str | None, api_key: str | None) -> Any:
    from service.cli.client import ApiClient

    settings = Settings()
    return ApiClient(api_url or settings.api_url, api_key or settings.api_key)


def out_console() -> Console:
    """stdout: as wide as the terminal, or unlimited when piped (a table is never cut to 80 columns)."""
    return Console() if sys.stdout.isatty() else Console(width=10_000, soft_wrap=False)
