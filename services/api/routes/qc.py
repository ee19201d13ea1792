"""QC: an episode's verdict and gates, reviewer overrides, and the dashboard summary."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Query

from services import orchestrator
from services.api.deps import CtxDep, Reader, Reviewer
from services.api.routes.episodes import _naive, _not_alias, load, view
from services.api.schemas import EpisodeOut, OverrideBody
from services.models import Episode, QcResult
from services.qc_summary import qc_summary
from services.views import qc_view, resolve

router = APIRouter(tags=["qc"])


@router.get("/v1/episodes/{episode_id}/qc", summary="The QC verdict and its gates (and any override)")
def get_qc(episode_id: str, ctx: CtxDep, p: Reader) -> dict:
    ep = load(ctx, p.project, episode_id)
    with ctx.db.session() as s:
        ep = resolve(s, s.get(Episode, ep.id))
        qc = qc_view(s.get(QcResult, ep.id))
    if qc is None:
        raise HTTPException(404, f"episode {episode_id} has no QC verdict yet (state {ep.state}; "
                                 f"plan {', '.join(ep.plan or [])})")
    return {"episode_id": episode_id, "state": ep.state, **qc}


@router.post("/v1/episodes/{episode_id}/qc/override", response_model=EpisodeOut,
             summary="A reviewer's verdict with its reason (pass publishes, fail withdraws)")
def override(episode_id: str, body: OverrideBody, ctx: CtxDep, p: Reviewer) -> dict:
    ep = load(ctx, p.project, episode_id)
    _not_alias(ep)
    orchestrator.override_qc(ctx, ep.id, body.verdict, body.reason, p.key_id)
    return view(ctx, ep.id)


@router.get("/v1/qc/summary", summary="Dashboard: counts by state and failing gate, fitted scale, "
                                      "stage durations, throughput over time")
def summary(ctx: CtxDep, p: Reader, since: dt.datetime | None = None, until: dt.datetime | None = None,
            gate: str | None = None,
            bucket: Annotated[Literal["hour", "day"], Query()] = "hour") -> dict:
    with ctx.db.session() as s:
        return qc_summary(s, p.project, _naive(since) if since else None, _naive(until) if until else None,
                          gate, bucket)
