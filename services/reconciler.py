"""The reconciler (run by Celery beat, or a timer in embedded mode): heals lost and stale work.

Each pass, from the database alone:

1. **stale**: a ``running`` run whose lease expired (its worker died or hung) is put back to
   ``queued`` and re-sent — the old worker, if it wakes up, has lost the lease and records nothing;
2. **lost**: a ``queued`` run whose message has not been picked up after ``resend_after_s``
   (doubling per re-send) is re-sent; a duplicate finds the run leased or done and does nothing;
3. **stuck**: an active episode with a ready ``pending`` stage, or with every stage done but
   not finished, is advanced (a task that died between its record and its dispatch);
4. **webhooks**: a pending delivery past its next attempt time is re-sent.

All changes are conditional updates, so passes running concurrently stay correct.
"""

from __future__ import annotations

import datetime as dt
import logging
from dataclasses import dataclass, field

from sqlalchemy import select, update

from services import orchestrator
from services.context import ServiceContext
from services.models import (ACTIVE_STATES, CANCELED, PENDING, QUEUED, RUNNING, Episode, StageRun,
                             WebhookDelivery, new_id, utcnow)

log = logging.getLogger(__name__)


@dataclass
class ReconcileReport:
    """What one pass did (stage runs as ``episode/stage``)."""

    stale: list[str] = field(default_factory=list)
    lost: list[str] = field(default_factory=list)
    advanced: list[str] = field(default_factory=list)
    webhooks: list[int] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"stale": self.stale, "lost": self.lost, "advanced": self.advanced,
                "webhooks": self.webhooks}


def reconcile(ctx: ServiceContext, now: dt.datetime | None = None, startup: bool = False,
              limit: int = 500) -> ReconcileReport:
    """One pass (see the module docstring).

    Args:
        ctx: the service context.
        now: the time to judge by (default: now).
        startup: embedded start-up: every queued message and every lease of the previous
            process are gone, so re-send them all at once.
        limit: most rows looked at per kind.
    """
    now = now or utcnow()
    rep = ReconcileReport()
    out = orchestrator.Outbox()
    with ctx.db.session() as s:
        stale_q = select(StageRun).where(StageRun.status == RUNNING)
        if not startup:
            stale_q = stale_q.where(StageRun.lease_expires_at < now)
        for run in s.scalars(stale_q.limit(limit)):
            mid = new_id()
            cond = [StageRun.id == run.id, StageRun.status == RUNNING, StageRun.lease_token == run.lease_token]
            if not startup:
                cond.append(StageRun.lease_expires_at < now)
            r = s.execute(update(StageRun).where(*cond)
                          .values(status=QUEUED, dispatched_at=now, celery_id=mid, lease_expires_at=None,
                                  dispatch_count=StageRun.dispatch_count + 1,
                                  message=f"re-sent: lease of {run.lease_owner} expired")
                          .execution_options(synchronize_session=False))
            if r.rowcount == 1:
                out.stages.append((run.episode_id, run.stage, mid))
                rep.stale.append(f"{run.episode_id}/{run.stage}")
        for run in s.scalars(select(StageRun).where(StageRun.status == QUEUED).limit(limit)):
            ep_state = s.scalar(select(Episode.state).where(Episode.id == run.episode_id))
            if ep_state not in ACTIVE_STATES:
                s.execute(update(StageRun).where(StageRun.id == run.id, StageRun.status == QUEUED)
                          .values(status=CANCELED, message=f"episode {ep_state}")
                          .execution_options(synchronize_session=False))
                continue
            wait = ctx.settings.resend_after_s * 2.0 ** min(max(0, run.dispatch_count - 1), 4)
            due = startup or run.dispatched_at is None or run.dispatched_at + dt.timedelta(seconds=wait) < now
            if not due:
                continue
            mid = new_id()
            r = s.execute(update(StageRun)
                          .where(StageRun.id == run.id, StageRun.status == QUEUED,
                                 StageRun.dispatch_count == run.dispatch_count)
                          .values(dispatched_at=now, celery_id=mid, dispatch_count=StageRun.dispatch_count + 1)
                          .execution_options(synchronize_session=False))
            if r.rowcount == 1:
                out.stages.append((run.episode_id, run.stage, mid))
                rep.lost.append(f"{run.episode_id}/{run.stage}")
        active = list(s.scalars(select(Episode.id).where(Episode.state.in_(ACTIVE_STATES))
                                .order_by(Episode.updated_at).limit(limit)))
        hooks = list(s.scalars(select(WebhookDelivery.id)
                               .where(WebhookDelivery.status == PENDING, WebhookDelivery.next_attempt_at < now)
                               .limit(limit)))
    out.flush(ctx)
    for episode_id in active:
        sent = orchestrator.advance(ctx, episode_id)
        rep.advanced.extend(f"{episode_id}/{n}" for n in sent)
    for d in hooks:
        ctx.dispatcher.send_webhook(d)
        rep.webhooks.append(d)
    if rep.stale or rep.lost or rep.advanced:
        log.info("reconciler: %s", rep.to_dict())
    return rep
