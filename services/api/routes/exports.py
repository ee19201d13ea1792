"""Exports of published labels: ``GET /v1/episodes/{id}/exports/{format}`` (read scope).

The export is built on request from the stored label folder (downloaded to a scratch folder
through the object store) with the library's :func:`megovista_core.labels.exports.export_labels`
and streamed back: one file (``egodex-hdf5``, ``foxglove-mcap``, ``rerun``) or, for
``lerobot``, the dataset folder as a zip. ``with_recording=true`` also fetches the episode's
recording for the MID images (``foxglove-mcap``, ``rerun``) and intrinsics (``egodex-hdf5``).
An export whose library is not installed on the API host (the ``export`` extra) is a 501.
"""

from __future__ import annotations

import shutil
import tempfile
import zipfile
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, BackgroundTasks, HTTPException, Query
from fastapi.responses import FileResponse

from megovista_core.errors import InputError
from megovista_core.labels.exports import FORMATS, check_available, export_format, export_labels
from services.api.deps import CtxDep, Reader
from services.api.routes.labels import _published
from services.storage import keys

router = APIRouter(prefix="/v1/episodes", tags=["exports"])


def _zip_folder(folder: Path, dest: Path) -> None:
    with zipfile.ZipFile(dest, "w", zipfile.ZIP_DEFLATED) as z:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                z.write(p, p.relative_to(folder).as_posix())


@router.get("/{episode_id}/exports/{fmt}",
            summary="The published labels as lerobot (zip) | egodex-hdf5 | foxglove-mcap | rerun",
            response_class=FileResponse,
            responses={200: {"content": {"application/octet-stream": {}, "application/zip": {}}},
                       409: {"description": "not published yet"},
                       501: {"description": "the export's library is not installed on the server"}})
def export(episode_id: str, fmt: str, ctx: CtxDep, p: Reader, cleanup: BackgroundTasks,
           with_recording: Annotated[bool, Query(description="include the MID images / intrinsics "
                                                             "(fetches the recording)")] = False,
           image_every: Annotated[int, Query(ge=1, le=1000, description="every N-th MID image")] = 1,
           task: Annotated[str | None, Query(max_length=500, description="lerobot: the task text")] = None,
           ) -> FileResponse:
    if fmt not in FORMATS:
        raise HTTPException(404, f"no export format {fmt!r}; formats: {', '.join(FORMATS)}")
    f = export_format(fmt)
    try:
        check_available(f)
    except InputError as e:
        raise HTTPException(501, e.message) from None
    ep = _published(ctx, p.project, episode_id)
    scratch = Path(ctx.settings.work_dir) / "exports"
    scratch.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f"{ep.id}-{fmt}-", dir=scratch))
    try:
        labels = tmp / "labels"
        ctx.store.download_folder(keys.labels_prefix(ep.id), labels)
        options: dict = {}
        recording = None
        if with_recording and fmt != "lerobot":
            if not ep.recording_key:
                raise HTTPException(409, f"episode {ep.id} has no stored recording")
            recording = tmp / "recording.mcap"
            ctx.store.get_file(ep.recording_key, recording)
            if f.images:
                options["image_every"] = image_every
        if task and fmt == "lerobot":
            options["task"] = task
        out = tmp / (f"{episode_id}-lerobot" if f.target == "dir" else f"{episode_id}{f.suffix}")
        export_labels(fmt, labels, out, recording=recording, **options)
        if f.target == "dir":
            path = tmp / f"{episode_id}-lerobot.zip"
            _zip_folder(out, path)
        else:
            path = out
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    cleanup.add_task(shutil.rmtree, tmp, ignore_errors=True)  # once the file is sent
    return FileResponse(path, media_type=f.media_type, filename=path.name)
