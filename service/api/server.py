"""``casrl serve``: uvicorn around the app, refusing to expose an open API.

With no API key configured every write is open, so the server binds 127.0.0.1 whatever
host was asked for, and says so.
"""

from __future__ import annotations

import ipaddress
import logging

from service.core.settings import Settings

log = logging.getLogger("casrl.service")


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def effective_host(settings: Settings, host: str | None = None) -> str:
    host = host or settings.host
    if not settings.auth_enabled and not _is_loopback(host):
        log.warning("no API key configured (CASRL_API_KEYS): binding 127.0.0.1 instead of %s", host)
        return "127.0.0.1"
    return host


def serve(
    settings: Settings, host: str | None = None, port: int | None = None, log_level: str = "info", access_log: bool = True
) -> None:
    """``access_log=False`` (the CLI's default; ``casrl -v`` turns it on) drops uvicorn's line per request."""
    import uvicorn

    from service.api.app import create_app

    bind = effective_host(settings, host)
    if not settings.auth_enabled:
        log.warning("writes are open (no API key); serving on http://%s:%s only", bind, port or settings.port)
    uvicorn.run(create_app(settings), host=bind, port=port or settings.port, log_level=log_level, access_log=access_log)
