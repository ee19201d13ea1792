"""Liveness and readiness (no key needed) and Prometheus metrics (a metrics token or an admin key)."""

from __future__ import annotations

import hmac

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import JSONResponse, Response
from sqlalchemy import func, select

from services.api.deps import Bearer, CtxDep, KeyHeader, presented_key
from services.auth import authenticate
from services.metrics import CONTENT_TYPE, make_registry, render
from services.models import RUNNING, StageRun, utcnow

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="The process answers")
def healthz() -> dict:
    return {"status": "ok"}


def stale_runs(ctx) -> dict:
    """Running stage runs whose lease expired (a lost worker not yet healed): how many, and for
    how long the oldest has been stale."""
    now = utcnow()
    with ctx.db.session() as s:
        n, oldest = s.execute(select(func.count(), func.min(StageRun.lease_expires_at))
                              .where(StageRun.status == RUNNING, StageRun.lease_expires_at < now)).one()
    return {"stale_runs": int(n or 0),
            "oldest_stale_s": None if oldest is None else round((now - oldest).total_seconds(), 1)}


@router.get("/readyz", summary="The database, the object store and the broker answer; stale stage runs")
def readyz(ctx: CtxDep) -> JSONResponse:
    checks = {}
    for name, fn in (("database", ctx.db.ping), ("store", ctx.store.ping), ("broker", ctx.dispatcher.ping)):
        try:
            fn()
            checks[name] = "ok"
        except Exception as e:
            checks[name] = f"error: {type(e).__name__}"
    ok = all(v == "ok" for v in checks.values())
    body = {"ready": ok, "checks": checks, "plan": list(ctx.plan.stages),
            "publication_rule": ctx.plan.publication_rule}
    if checks["database"] == "ok":
        body.update(stale_runs(ctx))
        # a run stale for longer than two reconciler periods means nobody is healing the fleet
        late = body["oldest_stale_s"] is not None and body["oldest_stale_s"] > 2 * ctx.settings.reconcile_interval_s
        body["reconciler"] = "behind" if late else "ok"
    return JSONResponse(body, status_code=200 if ok else 503)


@router.get("/metrics", summary="Prometheus metrics: queue depth, stage durations, failures "
                                "(Bearer metrics token: the fleet; an admin key: its project)")
def metrics(request: Request, ctx: CtxDep, bearer: Bearer, header: KeyHeader) -> Response:
    given = presented_key(bearer, header)
    token = ctx.settings.metrics_token
    if given and token and hmac.compare_digest(given.encode(), token.encode()):
        project = None
    else:
        p = authenticate(ctx.db, given)
        if p is None:
            raise HTTPException(401, "metrics need the metrics token or an admin API key",
                                headers={"WWW-Authenticate": "Bearer"})
        if not p.has("admin"):
            raise HTTPException(403, "this key lacks the 'admin' scope")
        project = p.project
    return Response(render(make_registry(ctx, project)), media_type=CONTENT_TYPE)
