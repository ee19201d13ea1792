"""Typed dependencies: the service context and the calling key's principal, scope-checked."""

from __future__ import annotations

from typing import Annotated, Callable

from fastapi import Depends, HTTPException, Request
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from services.auth import Principal, authenticate
from services.context import ServiceContext

_bearer = HTTPBearer(auto_error=False)
_header = APIKeyHeader(name="X-API-Key", auto_error=False)


def get_ctx(request: Request) -> ServiceContext:
    return request.app.state.ctx


CtxDep = Annotated[ServiceContext, Depends(get_ctx)]


def _principal(ctx: CtxDep, bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
               header: Annotated[str | None, Depends(_header)]) -> Principal:
    key = bearer.credentials if bearer is not None else header
    p = authenticate(ctx.db, key)
    if p is None:
        raise HTTPException(401, "missing, unknown or revoked API key",
                            headers={"WWW-Authenticate": "Bearer"})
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
