"""Review: what the QC dashboard (``/dashboard``) needs beyond the rest of the API.

- ``GET /v1/review/me`` — the calling key's project and scopes (the page hides what it cannot do);
- ``GET /v1/review/episodes`` — the episode list with QC verdict, failing gates, fitted scale,
  duration and the progress of running stages; filtered, searched, sorted, paged;
- ``GET /v1/episodes/{id}/review/plots`` — decimated series from the episode's stage
  artifacts: the head trajectory, per-hand coverage over time, finger speed with the
  frozen/spike flags, the fitted scale by route with its uncertainty, masked segments and the
  frames the gates name;
- ``GET /v1/episodes/{id}/review/frames/{frame}.jpg`` — the MID image of a rig frame with the
  label skeletons projected;
- ``GET /v1/review/fleet`` — the project's stage queues, the workers seen, stage duration and
  queue-wait percentiles.

Every route needs the read scope and sees only the caller's project (another project's
episode is a 404). The read models are :mod:`services.review`.
"""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Path, Query
from fastapi.responses import Response

from services import review
from services.api.deps import CtxDep, Reader
from services.api.routes.episodes import load
from services.auth import Principal
from services.context import ServiceContext
from services.models import EPISODE_STATES, Episode
from services.views import resolve

router = APIRouter(tags=["review"])


def _work(ctx: ServiceContext, p: Principal, episode_id: str) -> Episode:
    """The caller's episode (404 otherwise), resolved to the one holding the work."""
    ep = load(ctx, p.project, episode_id)
    with ctx.db.session() as s:
        return resolve(s, s.get(Episode, ep.id))


@router.get("/v1/review/me", summary="The calling key's project and scopes (for the dashboard)")
def me(p: Reader) -> dict:
    return {"project": p.project, "scopes": sorted(p.scopes)}


@router.get("/v1/review/episodes",
            summary="Episodes with verdict, failing gates, fitted scale, duration and live stage progress")
def episodes(ctx: CtxDep, p: Reader,
             state: Annotated[str | None, Query(description="an episode state, or 'active'")] = None,
             verdict: Annotated[Literal["pass", "fail", "none", "overridden"] | None,
                                Query(description="the effective QC verdict")] = None,
             gate: Annotated[str | None, Query(max_length=100, description="QC failed this gate")] = None,
             q: Annotated[str | None, Query(max_length=200, description="part of the name, or the id's start")] = None,
             sort: Literal["created_at", "name", "state", "verdict", "duration", "fitted_scale",
                           "progress"] = "created_at",
             order: Literal["asc", "desc"] = "desc",
             limit: Annotated[int, Query(ge=1, le=200)] = 50,
             offset: Annotated[int, Query(ge=0)] = 0) -> dict:
    if state is not None and state not in EPISODE_STATES + ("active",):
        raise HTTPException(422, f"state must be one of {', '.join(EPISODE_STATES)} or active")
    return review.episode_list(ctx, p.project, state, verdict, gate, q, sort, order, limit, offset)


@router.get("/v1/episodes/{episode_id}/review/plots",
            summary="Plot data from the stage artifacts: head trajectory, hand coverage, finger speed "
                    "with the QC flags, fitted scale with its uncertainty, masked segments, flagged frames")
def plots(episode_id: str, ctx: CtxDep, p: Reader) -> dict:
    return {"episode_id": episode_id, **review.plot_data(ctx, _work(ctx, p, episode_id))}


@router.get("/v1/episodes/{episode_id}/review/frames/{frame}.jpg",
            summary="The MID image of a rig frame with the label skeletons projected (JPEG)",
            response_class=Response, responses={200: {"content": {"image/jpeg": {}}}})
def frame(episode_id: str, frame: Annotated[int, Path(ge=0, le=10 ** 9)], ctx: CtxDep, p: Reader,
          width: Annotated[int, Query(ge=64, le=1024, description="pixels")] = 320) -> Response:
    try:
        jpeg, ns, drawn = review.frame_jpeg(ctx, _work(ctx, p, episode_id), frame, width)
    except review.NoFrame as e:
        raise HTTPException(404, str(e)) from None
    return Response(jpeg, media_type="image/jpeg",
                    headers={"Cache-Control": "private, max-age=3600", "X-Frame-Timestamp-Ns": str(ns),
                             "X-Hands-Drawn": ",".join(drawn) or "none"})


@router.get("/v1/review/fleet",
            summary="The project's stage queues, the workers seen, stage duration and queue-wait percentiles")
def fleet(ctx: CtxDep, p: Reader,
          window_min: Annotated[int, Query(ge=1, le=24 * 60, description="workers seen in the last N minutes")] = 15,
          hours: Annotated[int, Query(ge=1, le=24 * 90, description="percentiles over the last N hours")] = 24
          ) -> dict:
    return review.fleet_numbers(ctx, p.project, window_min, hours)
