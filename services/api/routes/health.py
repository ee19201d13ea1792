"""Liveness, readiness and Prometheus metrics (no key needed)."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response

from services.api.deps import CtxDep
from services.metrics import CONTENT_TYPE, render

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="The process answers")
def healthz() -> dict:
    return {"status": "ok"}


@router.get("/readyz", summary="The database, the object store and the broker answer")
def readyz(ctx: CtxDep) -> JSONResponse:
    checks = {}
    for name, fn in (("database", ctx.db.ping), ("store", ctx.store.ping), ("broker", ctx.dispatcher.ping)):
        try:
            fn()
            checks[name] = "ok"
        except Exception as e:
            checks[name] = f"error: {type(e).__name__}: {e}"[:300]
    ok = all(v == "ok" for v in checks.values())
    return JSONResponse({"ready": ok, "checks": checks, "plan": list(ctx.plan.stages),
                         "publication_rule": ctx.plan.publication_rule}, status_code=200 if ok else 503)


@router.get("/metrics", summary="Prometheus metrics: queue depth, stage durations, failures")
def metrics(request: Request) -> Response:
    return Response(render(request.app.state.metrics), media_type=CONTENT_TYPE)
