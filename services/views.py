"""Read models for the API: an episode with its stages, QC and errors, as JSON-ready dicts.

Every lookup is scoped to a project: an episode of another project is *not found* (404), never
*forbidden*, so a key cannot even learn that it exists.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from services.context import ServiceContext
from services.models import Episode, QcResult, StageRun, UploadPart
from services.redact import public_error, redact


def iso(t: dt.datetime | None) -> str | None:
    return None if t is None else t.isoformat(timespec="milliseconds") + "Z"


def get_episode(s: Session, project: str, episode_id: str) -> Episode | None:
    """The episode if it belongs to ``project``."""
    ep = s.get(Episode, episode_id) if len(episode_id) <= 32 else None
    if ep is None or ep.project != project:
        return None
    return ep


def resolve(s: Session, ep: Episode) -> Episode:
    """The episode that holds the work: the original of a deduplicated upload, else itself."""
    if ep.duplicate_of:
        orig = s.get(Episode, ep.duplicate_of)
        if orig is not None and orig.project == ep.project:
            return orig
    return ep


def stage_view(run: StageRun) -> dict[str, Any]:
    return {"name": run.stage, "status": run.status, "progress": round(run.progress, 1),
            "message": redact(run.message), "attempt": run.attempt, "input_hash": run.input_hash,
            "artifact_key": run.artifact_key, "reused": run.reused, "queued_at": iso(run.dispatched_at),
            "started_at": iso(run.started_at), "finished_at": iso(run.finished_at),
            "wall_time_s": run.wall_time_s, "peak_rss_bytes": run.peak_rss_bytes,
            "heartbeat_at": iso(run.heartbeat_at), "error": public_error(run.error), "summary": run.summary}


def qc_view(qc: QcResult | None) -> dict[str, Any] | None:
    if qc is None:
        return None
    return {"verdict": qc.effective_verdict, "stage_verdict": qc.verdict, "gates": qc.gates,
            "failing_gates": qc.failing_gates, "fitted_scale": qc.fitted_scale,
            "created_at": iso(qc.created_at),
            "override": None if qc.override_verdict is None else {
                "verdict": qc.override_verdict, "reason": qc.override_reason, "by": qc.override_by,
                "at": iso(qc.override_at)}}


def load_episode_full(s: Session, project: str, episode_id: str
                      ) -> tuple[Episode, tuple[list[StageRun], QcResult | None]] | None:
    """The project's episode with its stage runs and QC result in one query (one database
    round trip for a poll of ``GET /v1/episodes/{id}``), for :func:`episode_view`'s
    ``prefetched``; None when it is not the project's."""
    if len(episode_id) > 32:
        return None
    rows = s.execute(select(Episode, StageRun, QcResult)
                     .outerjoin(StageRun, StageRun.episode_id == Episode.id)
                     .outerjoin(QcResult, QcResult.episode_id == Episode.id)
                     .where(Episode.id == episode_id)).all()
    if not rows or rows[0][0].project != project:
        return None
    return rows[0][0], ([r[1] for r in rows if r[1] is not None], rows[0][2])


def episode_view(ctx: ServiceContext, s: Session, ep: Episode, full: bool = True,
                 prefetched: tuple[list[StageRun], QcResult | None] | None = None) -> dict[str, Any]:
    """The API's episode object (a deduplicated upload shows its original's processing: state,
    stages, QC, labels; its own name, metadata, ``created_at`` and ``committed_at``, and
    ``finished_at``/``published_at`` no earlier than its own commit).

    ``prefetched``: ``ep``'s stage runs and QC result (:func:`load_episode_full`), used when
    ``ep`` is not a duplicate."""
    requested = ep
    ep = resolve(s, ep)
    if ep is not requested:
        prefetched = None
    out: dict[str, Any] = {
        "id": requested.id, "project": ep.project, "name": requested.name, "metadata": requested.meta,
        "state": ep.state, "duplicate_of": requested.duplicate_of, "sha256": ep.sha256,
        "size_bytes": ep.size_bytes, "created_at": iso(requested.created_at),
        "committed_at": iso(requested.committed_at), "started_at": iso(ep.started_at),
        "finished_at": iso(_not_before(ep.finished_at, requested.committed_at)),
        "published_at": iso(_not_before(ep.published_at, requested.committed_at)),
        "publish_count": ep.publish_count, "last_error": public_error(ep.last_error), "plan": ep.plan,
        "inputs": {k: {"sha256": v.get("sha256"), "size_bytes": v.get("size_bytes")}
                   for k, v in (ep.inputs or {}).items()},
    }
    if not full:
        return out
    run_rows = prefetched[0] if prefetched is not None else \
        s.scalars(select(StageRun).where(StageRun.episode_id == ep.id))
    runs = {r.stage: r for r in run_rows}
    out["stages"] = [stage_view(runs[n]) for n in (ep.plan or []) if n in runs]
    out["progress"] = round(sum(r.progress for r in runs.values()) / max(1, len(ep.plan or [])), 1)
    t0, t1 = ep.committed_at, ep.finished_at
    out["timings"] = {
        "queue_to_first_stage_s": _secs(ep.committed_at, ep.started_at),
        "total_s": _secs(t0, t1),
        "stages_s": {n: runs[n].wall_time_s for n in (ep.plan or []) if n in runs},
    }
    out["params"] = ep.params
    out["qc"] = qc_view(prefetched[1] if prefetched is not None else s.get(QcResult, ep.id))
    out["recording"] = ep.recording_summary
    if ep.state == "uploading":
        parts = list(s.scalars(select(UploadPart).where(UploadPart.episode_id == ep.id)
                               .order_by(UploadPart.number)))
        out["upload"] = {"parts": [{"n": p.number, "size_bytes": p.size_bytes, "sha256": p.sha256}
                                   for p in parts],
                         "bytes_received": sum(p.size_bytes for p in parts),
                         "max_part_bytes": ctx.settings.max_part_bytes}
    return out


def _not_before(t: dt.datetime | None, floor: dt.datetime | None) -> dt.datetime | None:
    """A duplicate finished (was published) when its original did, or at its own commit when
    the original had already finished: never before it existed."""
    if t is None or floor is None:
        return t
    return max(t, floor)


def _secs(a: dt.datetime | None, b: dt.datetime | None) -> float | None:
    return None if a is None or b is None else round((b - a).total_seconds(), 3)


def count_by_state(s: Session, project: str) -> dict[str, int]:
    rows = s.execute(select(Episode.state, func.count()).where(Episode.project == project,
                                                               Episode.duplicate_of.is_(None))
                     .group_by(Episode.state))
    return {state: int(n) for state, n in rows}
