"""API keys for every write: ``Authorization: Bearer <key>`` or ``X-API-Key: <key>``.

With no key configured the service is a single-user local tool: writes are open, and
the server refuses to bind anything but 127.0.0.1 (see ``service.api.server``).
"""

from __future__ import annotations

import hmac

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

bearer = HTTPBearer(auto_error=False, description="an API key from CASRL_API_KEYS")
api_key_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="an API key from CASRL_API_KEYS")


def key_ok(presented: str | None, keys: list[str]) -> bool:
    if not presented:
        return False
    # compare against every key so the time taken does not reveal which one matched
    matched = False
    for key in keys:
        matched |= hmac.compare_digest(presented.encode(), key.encode())
    return matched


def require_write(
    request: Request,
    credentials: HTTPAuthorizationCredentials | None = Depends(bearer),
    x_api_key: str | None = Depends(api_key_header),
) -> None:
    settings = request.app.state.ctx.settings
    if not settings.auth_enabled:
        return
    presented = credentials.credentials if credentials is not None else x_api_key
    if not key_ok(presented, settings.api_keys):
        raise HTTPException(
            status_code=status.HTTP_401_UNAUTHORIZED,
            detail="a valid API key is required for writes (Authorization: Bearer <key> or X-API-Key)",
            headers={"WWW-Authenticate": "Bearer"},
        )
