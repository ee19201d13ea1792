"""Typed dependencies: the service context and the calling key's principal, scope-checked."""

from __future__ import annotations

from typing import Annotated, Callable

from fastapi import Depends, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from services.auth import Principal, authenticate, recently_verified
from services.limits import retry_after_header
from services.context import ServiceContext

_bearer = HTTPBearer(auto_error=False)
_header = APIKeyHeader(name="X-API-Key", auto_error=False)


# The dependencies are ``async`` and do no blocking work on the event loop (a key not verified
# recently is looked up on a worker thread): a sync dependency costs a thread-pool hop per
# request each, which under load cost more than the endpoint itself.
async def get_ctx(request: Request) -> ServiceContext:
    return request.app.state.ctx


CtxDep = Annotated[ServiceContext, Depends(get_ctx)]


def presented_key(bearer: HTTPAuthorizationCredentials | None, header: str | None) -> str | None:
    return bearer.credentials if bearer is not None else header


async def _principal(request: Request, ctx: CtxDep,
                     bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
                     header: Annotated[str | None, Depends(_header)]) -> Principal:
    key, ttl = presented_key(bearer, header), ctx.settings.auth_cache_s
    p = recently_verified(ctx.db, key) if ttl > 0 else None
    if p is None:
        p = await run_in_threadpool(authenticate, ctx.db, key, ttl)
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

    async def dep(p: Annotated[Principal, Depends(_principal)]) -> Principal:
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
