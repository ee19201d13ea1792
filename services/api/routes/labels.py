"""Labels: downloadable only once published — the whole folder as a zip, or one file."""

from __future__ import annotations

import tempfile
import zipfile

from fastapi import APIRouter, HTTPException
from fastapi.responses import Response, StreamingResponse

from services.api.deps import CtxDep, Reader
from services.api.routes.episodes import load
from services.models import PUBLISHED, Episode
from services.storage import ObjectNotFound, keys
from services.views import resolve

router = APIRouter(prefix="/v1/episodes", tags=["labels"])


def _published(ctx, project: str, episode_id: str) -> Episode:
    ep = load(ctx, project, episode_id)
    with ctx.db.session() as s:
        ep = resolve(s, s.get(Episode, ep.id))
    if ep.state != PUBLISHED:
        raise HTTPException(409, f"labels are available once published; the episode is {ep.state}")
    return ep


@router.get("/{episode_id}/labels", summary="The label folder (DESIGN 4.4) as a zip, once published",
            response_class=StreamingResponse, responses={200: {"content": {"application/zip": {}}}})
def labels_zip(episode_id: str, ctx: CtxDep, p: Reader) -> StreamingResponse:
    ep = _published(ctx, p.project, episode_id)
    prefix = keys.labels_prefix(ep.id)
    spool = tempfile.SpooledTemporaryFile(max_size=64 << 20)
    with zipfile.ZipFile(spool, "w", zipfile.ZIP_DEFLATED) as z:
        for key in ctx.store.list(prefix):
            with ctx.store.open(key) as src, z.open(key[len(prefix):], "w") as dst:
                while True:
                    b = src.read(1 << 20)
                    if not b:
                        break
                    dst.write(b)
    spool.seek(0)

    def body():
        with spool:
            while True:
                b = spool.read(1 << 20)
                if not b:
                    return
                yield b

    return StreamingResponse(body(), media_type="application/zip",
                             headers={"Content-Disposition": f'attachment; filename="{episode_id}-labels.zip"'})


@router.get("/{episode_id}/label-files", summary="The published label files (paths and sizes)")
def labels_list(episode_id: str, ctx: CtxDep, p: Reader) -> list[dict]:
    ep = _published(ctx, p.project, episode_id)
    prefix = keys.labels_prefix(ep.id)
    return [{"path": k[len(prefix):], "size_bytes": ctx.store.size(k)} for k in ctx.store.list(prefix)]


@router.get("/{episode_id}/labels/{path:path}", summary="One published label file")
def labels_file(episode_id: str, path: str, ctx: CtxDep, p: Reader) -> Response:
    ep = _published(ctx, p.project, episode_id)
    try:
        key = keys.check_key(keys.labels_prefix(ep.id) + path)
        data = ctx.store.get_bytes(key)
    except (ObjectNotFound, ValueError):
        raise HTTPException(404, f"no label file {path}") from None
    media = "application/json" if path.endswith(".json") else "application/octet-stream"
    if path.endswith((".csv", ".tum", ".jsonl")):
        media = "text/plain; charset=utf-8"
    return Response(data, media_type=media)
