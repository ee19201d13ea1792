"""Episodes: upload (init, parts, user inputs, commit), list, status, cancel, restart."""

from __future__ import annotations

import datetime as dt
import tempfile
from typing import Annotated

from fastapi import APIRouter, Header, HTTPException, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import func, select

from megovista_core.errors import InputError
from services import orchestrator, uploads
from services.api.deps import CtxDep, Reader, Uploader
from services.api.schemas import (CommitBody, CommitOut, EpisodeCreate, EpisodeList, EpisodeOut, InputOut,
                                  PartOut, RestartBody)
from services.context import ServiceContext
from services.models import EPISODE_STATES, Episode, QcResult
from services.views import episode_view, get_episode, load_episode_full

router = APIRouter(prefix="/v1/episodes", tags=["episodes"])


def load(ctx: ServiceContext, project: str, episode_id: str) -> Episode:
    """The caller's episode, or 404 (also for another project's: never 403)."""
    with ctx.db.session() as s:
        ep = get_episode(s, project, episode_id)
    if ep is None:
        raise HTTPException(404, f"no episode {episode_id}")
    return ep


def view(ctx: ServiceContext, episode_id: str, full: bool = True) -> dict:
    with ctx.db.session() as s:
        return episode_view(ctx, s, s.get(Episode, episode_id), full=full)


@router.post("", response_model=EpisodeOut, status_code=201,
             summary="Open an upload (init); retried with the same idempotency key it returns the same episode")
def create(body: EpisodeCreate, ctx: CtxDep, p: Uploader, response: Response) -> dict:
    ep, created = uploads.create_episode(ctx, p.project, p.key_id, uploads.NewEpisode(**body.model_dump()))
    if not created:
        response.status_code = 200
    return view(ctx, ep.id)


async def _receive(request: Request, limit: int, what: str, store) -> dict:
    """The request body, spooled (at most ``limit`` bytes), handed to ``store(chunks)`` on a
    worker thread."""
    spool = tempfile.SpooledTemporaryFile(max_size=16 << 20)
    size = 0
    try:
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit:
                raise InputError(f"{what} larger than {limit} bytes", field=what, rule="max_part_bytes")
            spool.write(chunk)
        spool.seek(0)

        def chunks():
            while b := spool.read(1 << 20):
                yield b

        return await run_in_threadpool(store, chunks())
    finally:
        spool.close()


@router.put("/{episode_id}/parts/{n}", response_model=PartOut,
            summary="Upload part n (1-based, any order; a re-sent part overwrites)")
async def put_part(episode_id: str, n: int, request: Request, ctx: CtxDep, p: Uploader,
                   x_part_sha256: Annotated[str | None, Header()] = None) -> dict:
    ep = await run_in_threadpool(load, ctx, p.project, episode_id)
    part = await _receive(request, ctx.settings.max_part_bytes, "n",
                          lambda chunks: uploads.put_part(ctx, ep, n, chunks, x_part_sha256))
    return {"n": part.number, "size_bytes": part.size_bytes, "sha256": part.sha256}


@router.put("/{episode_id}/inputs/{name}", response_model=InputOut,
            summary="Before commit: a user input, e.g. external detections (DESIGN 4.2 JSON Lines) "
                    "as the body; checked against the recording at commit; a re-sent input overwrites")
async def put_input(episode_id: str, name: str, request: Request, ctx: CtxDep, p: Uploader,
                    x_sha256: Annotated[str | None, Header()] = None) -> dict:
    ep = await run_in_threadpool(load, ctx, p.project, episode_id)
    return await _receive(request, ctx.settings.max_part_bytes, name,
                          lambda chunks: uploads.put_input(ctx, ep, name, chunks, x_sha256))


@router.get("/{episode_id}/parts", response_model=list[PartOut], summary="Parts received so far (to resume)")
def list_parts(episode_id: str, ctx: CtxDep, p: Uploader) -> list[dict]:
    load(ctx, p.project, episode_id)
    return [{"n": x.number, "size_bytes": x.size_bytes, "sha256": x.sha256}
            for x in uploads.list_parts(ctx, episode_id)]


@router.post("/{episode_id}/commit", response_model=CommitOut, status_code=202,
             summary="Verify size and sha256, validate the MCAP, queue (or point at an identical upload)")
def commit(episode_id: str, ctx: CtxDep, p: Uploader, response: Response,
           body: CommitBody | None = None) -> dict:
    ep = load(ctx, p.project, episode_id)
    body = body or CommitBody()
    ep, original = uploads.commit(ctx, ep, body.size_bytes, body.sha256, body.parts)
    out = view(ctx, ep.id)
    out["deduplicated"] = original is not None
    if original is not None:
        response.status_code = 200
    return out


@router.get("", response_model=EpisodeList, summary="The project's episodes, newest first")
def list_episodes(ctx: CtxDep, p: Reader,
                  state: Annotated[str | None, Query(description="one of the episode states")] = None,
                  since: dt.datetime | None = None, until: dt.datetime | None = None,
                  gate: Annotated[str | None, Query(description="QC failed this gate")] = None,
                  limit: Annotated[int, Query(ge=1, le=500)] = 50,
                  offset: Annotated[int, Query(ge=0)] = 0) -> dict:
    if state is not None and state not in EPISODE_STATES:
        raise InputError(f"state must be one of {', '.join(EPISODE_STATES)}", field="state")
    q = select(Episode).where(Episode.project == p.project)
    if state:
        q = q.where(Episode.state == state)
    if since:
        q = q.where(Episode.created_at >= _naive(since))
    if until:
        q = q.where(Episode.created_at < _naive(until))
    with ctx.db.session() as s:
        if gate:
            failing = {r.episode_id for r in s.scalars(
                select(QcResult).join(Episode, Episode.id == QcResult.episode_id)
                .where(Episode.project == p.project)) if gate in (r.failing_gates or [])}
            q = q.where(Episode.id.in_(failing or {""}))
        total = s.scalar(select(func.count()).select_from(q.subquery()))
        rows = list(s.scalars(q.order_by(Episode.created_at.desc()).limit(limit).offset(offset)))
        return {"items": [episode_view(ctx, s, e, full=False) for e in rows], "total": int(total or 0)}


def _naive(t: dt.datetime) -> dt.datetime:
    return t.astimezone(dt.timezone.utc).replace(tzinfo=None) if t.tzinfo else t


@router.get("/{episode_id}", response_model=EpisodeOut,
            summary="State, per-stage progress (0-100) and timings, last_error with its stage")
def get(episode_id: str, ctx: CtxDep, p: Reader) -> dict:
    with ctx.db.session() as s:  # one session and, unless a duplicate, one query per poll
        found = load_episode_full(s, p.project, episode_id)
        if found is None:
            raise HTTPException(404, f"no episode {episode_id}")
        return episode_view(ctx, s, found[0], prefetched=found[1])


def _not_alias(ep: Episode) -> None:
    if ep.duplicate_of:
        raise orchestrator.Conflict(f"episode {ep.id} is a duplicate of {ep.duplicate_of}; act on that one",
                                    field="duplicate_of")


@router.post("/{episode_id}/cancel", response_model=EpisodeOut, summary="Cancel (cooperative for running stages)")
def cancel(episode_id: str, ctx: CtxDep, p: Uploader) -> dict:
    ep = load(ctx, p.project, episode_id)
    _not_alias(ep)
    orchestrator.cancel(ctx, ep.id)
    return view(ctx, ep.id)


@router.post("/{episode_id}/restart", response_model=EpisodeOut, status_code=202,
             summary="Run again from a stage; earlier artifacts are reused (found by input hash)")
def restart(episode_id: str, ctx: CtxDep, p: Uploader, from_stage: str | None = None,
            body: RestartBody | None = None) -> dict:
    ep = load(ctx, p.project, episode_id)
    _not_alias(ep)
    orchestrator.restart(ctx, ep.id, from_stage, (body.params if body else None) or None)
    return view(ctx, ep.id)
