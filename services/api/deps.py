"""Typed dependencies: the service context and the calling key's principal, scope-checked."""

from __future__ import annotations

from typing import Annotated, Callable

from fastapi import Depends, HTTPException, Request
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from services.auth import Principal, authenticate
from services.limits import retry_after_header
from services.context import ServiceContext

_bearer = HTTPBearer(auto_error=False)
_header = APIKeyHeader(name="X-API-Key", auto_error=False)


def get_ctx(request: Request) -> ServiceContext:
    return request.app.state.ctx


CtxDep = Annotated[ServiceContext, Depends(get_ctx)]


def presented_key(bearer: HTTPAuthorizationCredentials | None, header: str | None) -> str | None:
    return bearer.credentials if bearer is not None else header


def _principal(request: Request, ctx: CtxDep,
               bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
               header: Annotated[str | None, Depends(_header)]) -> Principal:
    p = authenticate(ctx.db, presented_key(bearer, header))
    if p is None:
        raise HTTPException(401, "missing, unknown or revoked API key",
                            headers={"WWW-Authenticate": "Bearer"})
    wait = request.app.state.limiter.take(p.key_id)
    if wait is not None:
        raise HTTPException(429, f"rate limit of this key exceeded ({ctx.settings.rate_limit_per_s:g}/s); "
                                 "retry later", headers={"Retry-After": retry_after_header(wait)})
    return p


def require(scope: str) -> Callable[..., Principal]:
    """A dependency that returns the principal when it has ``scope`` (or admin)."""

    def dep(p: Annotated[Principal, Depends(_principal)]) -> Principal:
        if not p.has(scope):
            raise HTTPException(403, f"this key lacks the {scope!r} scope")
        return p

    dep.__name__ = f"require_{scope}"
    return dep


Uploader = Annotated[Principal, Depends(require("upload"))]
Reader = Annotated[Principal, Depends(require("read"))]
Reviewer = Annotated[Principal, Depends(require("review"))]
Admin = Annotated[Principal, Depends(require("admin"))]
Bearer = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
KeyHeader = Annotated[str | None, Depends(_header)]
