"""The FastAPI application: built from a service context, never at import time."""

from __future__ import annotations

import logging
import time

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse
from sqlalchemy import exc as sa_exc

from megovista_core import __version__
from megovista_core.errors import InputError, TransientError
from services.api.dashboard import DASHBOARD_HTML
from services.api.routes import episodes, exports, health, labels, qc, review
from services.context import ServiceContext
from services.limits import QuotaExceeded, RateLimiter, retry_after_header
from services.orchestrator import Conflict

log = logging.getLogger(__name__)


def _error_body(e: InputError) -> dict:
    return {"detail": {"message": e.message, "topic": e.topic, "field": e.field, "rule": e.rule,
                       "text": str(e)}}


class ServerTiming:
    """Adds ``Server-Timing: app;dur=<ms>`` (request received to response headers, in this
    process) to every HTTP response: a client tells the server's time from its own queueing."""

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()

        async def timed(message) -> None:
            if message["type"] == "http.response.start":
                dur = f"app;dur={1000 * (time.perf_counter() - t0):.1f}".encode()
                message = {**message, "headers": [*message.get("headers", []), (b"server-timing", dur)]}
            await send(message)

        await self.app(scope, receive, timed)


def create_app(ctx: ServiceContext) -> FastAPI:
    """The API over ``ctx`` (OpenAPI at ``/openapi.json``, docs at ``/docs``)."""
    app = FastAPI(title="MEgoVista", version=__version__,
                  description="Upload head-mounted recordings; get QC-gated head and hand labels.")
    app.state.ctx = ctx
    app.state.limiter = RateLimiter(ctx.settings.rate_limit_per_s, ctx.settings.rate_limit_burst)

    @app.exception_handler(QuotaExceeded)
    async def _quota(_r: Request, e: QuotaExceeded) -> JSONResponse:
        return JSONResponse(_error_body(e), status_code=429,
                            headers={"Retry-After": retry_after_header(e.retry_after_s)})

    @app.exception_handler(RequestValidationError)
    async def _invalid_request(_r: Request, e: RequestValidationError) -> JSONResponse:
        # FastAPI's own handler echoes the input and fails (500) on a body that is not UTF-8
        # (found by tests/services/test_api_fuzz.py); the location, message and type suffice
        return JSONResponse({"detail": [{"loc": [str(x) for x in err.get("loc", ())],
                                         "msg": str(err.get("msg", "")), "type": str(err.get("type", ""))}
                                        for err in e.errors()]}, status_code=422)

    @app.exception_handler(Exception)
    async def _internal(r: Request, e: Exception) -> JSONResponse:
        # the traceback goes to the server log, never into a response
        log.exception("%s %s failed", r.method, r.url.path)
        return JSONResponse({"detail": {"message": "internal error; the server log has the details",
                                        "kind": "internal"}}, status_code=500)

    @app.exception_handler(sa_exc.DBAPIError)
    async def _database(r: Request, e: sa_exc.DBAPIError) -> JSONResponse:
        # the database restarting or unreachable is a 503 to retry, not an internal error
        if isinstance(e, (sa_exc.OperationalError, sa_exc.InterfaceError)) or e.connection_invalidated:
            log.warning("%s %s: the database did not answer (%s)", r.method, r.url.path, type(e.orig).__name__)
            return JSONResponse({"detail": {"message": "the database is unavailable; retry later",
                                            "kind": "unavailable"}}, status_code=503,
                                headers={"Retry-After": "5"})
        return await _internal(r, e)

    @app.exception_handler(sa_exc.TimeoutError)
    async def _pool_timeout(r: Request, e: sa_exc.TimeoutError) -> JSONResponse:
        log.warning("%s %s: no database connection free in time", r.method, r.url.path)
        return JSONResponse({"detail": {"message": "the database is busy; retry later", "kind": "unavailable"}},
                            status_code=503, headers={"Retry-After": "2"})

    @app.exception_handler(Conflict)
    async def _conflict(_r: Request, e: Conflict) -> JSONResponse:
        return JSONResponse(_error_body(e), status_code=409)

    @app.exception_handler(InputError)
    async def _input(_r: Request, e: InputError) -> JSONResponse:
        return JSONResponse(_error_body(e), status_code=422)

    @app.exception_handler(TransientError)
    async def _transient(_r: Request, e: TransientError) -> JSONResponse:
        return JSONResponse({"detail": {"message": str(e)}}, status_code=503, headers={"Retry-After": "5"})

    for r in (episodes.router, labels.router, exports.router, qc.router, health.router):
        app.include_router(r)
    app.include_router(review.router)  # what the dashboard needs beyond the rest
    app.add_middleware(ServerTiming)

    @app.get("/dashboard", response_class=HTMLResponse, include_in_schema=False)
    def dashboard() -> str:
        return DASHBOARD_HTML

    return app
