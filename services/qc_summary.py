"""Dashboard queries (``GET /v1/qc/summary``): what passed, what failed and why.

Counts by state and by failing gate, the fitted-scale distribution, stage durations and
throughput over time, for one project, filtered by creation date and by failing gate. The
numbers are computed from the database with portable SQL plus small reductions in Python, so
PostgreSQL and SQLite answer alike.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from services.models import Episode, Event, QcResult, StageRun, SUCCEEDED


def _stats(values: list[float]) -> dict[str, Any]:
    if not values:
        return {"count": 0}
    a = np.asarray(values, dtype=np.float64)
    return {"count": int(a.size), "mean": float(a.mean()), "min": float(a.min()),
            "p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def qc_summary(s: Session, project: str, since: dt.datetime | None = None, until: dt.datetime | None = None,
               gate: str | None = None, bucket: str = "hour") -> dict[str, Any]:
    """The dashboard's numbers for ``project``.

    Args:
        s: a session.
        project: the caller's project.
        since, until: creation-time window of the episodes counted (naive UTC).
        gate: only episodes whose QC failed this gate.
        bucket: throughput bucket, ``hour`` or ``day``.
    """
    q = select(Episode).where(Episode.project == project, Episode.duplicate_of.is_(None))
    if since is not None:
        q = q.where(Episode.created_at >= since)
    if until is not None:
        q = q.where(Episode.created_at < until)
    episodes = list(s.scalars(q))
    qcs = {r.episode_id: r for r in s.scalars(select(QcResult).where(
        QcResult.episode_id.in_([e.id for e in episodes])))} if episodes else {}
    if gate is not None:
        episodes = [e for e in episodes if e.id in qcs and gate in (qcs[e.id].failing_gates or [])]
    ids = [e.id for e in episodes]
    by_state: dict[str, int] = {}
    for e in episodes:
        by_state[e.state] = by_state.get(e.state, 0) + 1
    by_gate: dict[str, int] = {}
    for i in ids:
        for g in (qcs[i].failing_gates or []) if i in qcs else []:
            by_gate[str(g)] = by_gate.get(str(g), 0) + 1
    scales = [qcs[i].fitted_scale for i in ids if i in qcs and qcs[i].fitted_scale is not None]
    hist = None
    if scales:
        counts, edges = np.histogram(np.asarray(scales), bins=min(20, max(1, len(scales))))
        hist = {"edges": [float(x) for x in edges], "counts": [int(c) for c in counts]}
    durations: dict[str, list[float]] = {}
    if ids:
        for stage, wall in s.execute(select(StageRun.stage, StageRun.wall_time_s).where(
                StageRun.episode_id.in_(ids), StageRun.status == SUCCEEDED, StageRun.reused.is_(False),
                StageRun.wall_time_s.is_not(None))):
            durations.setdefault(stage, []).append(float(wall))
    step = dt.timedelta(hours=1) if bucket == "hour" else dt.timedelta(days=1)
    through: dict[str, dict[str, int]] = {}
    if ids:
        # episodes, not events: each episode counts once as queued (its first commit) and once
        # under its current final state (at its latest move into it) — a re-run that fails
        # again, or a restart that publishes again, is still one episode
        state_of = {e.id: e.state for e in episodes}
        first_queued: dict[str, dt.datetime] = {}
        last_final: dict[str, dt.datetime] = {}
        for eid, kind, at in s.execute(select(Event.episode_id, Event.kind, Event.at).where(
                Event.episode_id.in_(ids), Event.kind.in_(("state:published", "state:failed",
                                                           "state:qc_failed", "state:queued")))):
            state = kind.split(":", 1)[1]
            if state == "queued":
                if eid not in first_queued or at < first_queued[eid]:
                    first_queued[eid] = at
            elif state == state_of.get(eid) and (eid not in last_final or at > last_final[eid]):
                last_final[eid] = at

        def add(at: dt.datetime, what: str) -> None:
            row = through.setdefault(_floor(at, step).isoformat() + "Z",
                                     {"queued": 0, "published": 0, "failed": 0, "qc_failed": 0})
            row[what] += 1

        for eid, at in first_queued.items():
            add(at, "queued")
        for eid, at in last_final.items():
            add(at, state_of[eid])
    latencies = [(e.started_at - e.committed_at).total_seconds() for e in episodes
                 if e.started_at is not None and e.committed_at is not None]
    return {
        "project": project, "episodes": len(episodes),
        "by_state": by_state, "by_failing_gate": by_gate,
        "fitted_scale": {**_stats([float(x) for x in scales]), "histogram": hist},
        "stage_durations_s": {k: _stats(v) for k, v in durations.items()},
        "queue_to_first_stage_s": _stats(latencies),
        "throughput": [{"bucket_start": k, **v} for k, v in sorted(through.items())],
        "overrides": sum(1 for i in ids if i in qcs and qcs[i].override_verdict is not None),
    }


def _floor(t: dt.datetime, step: dt.timedelta) -> dt.datetime:
    if step >= dt.timedelta(days=1):
        return t.replace(hour=0, minute=0, second=0, microsecond=0)
    return t.replace(minute=0, second=0, microsecond=0)
