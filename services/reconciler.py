"""The reconciler (run by Celery beat, or a timer in embedded mode): heals lost and stale work.

Each pass, from the database alone:

1. **stale**: a ``running`` run whose lease expired (its worker died or hung) is put back to
   ``queued`` and re-sent — the old worker, if it wakes up, has lost the lease and records nothing;
2. **lost**: a ``queued`` run whose message has not been picked up after ``resend_after_s``
   (doubling per re-send) is re-sent; a duplicate finds the run leased or done and does nothing.
   When the broker may have lost messages (``dispatcher.broker_lost()``: restarted empty, or
   unreachable since this process's last pass) every queued run is re-sent at once, and —
   when the loss is certain — a ``broker:resent`` event on each of its episodes records the
   reason and the stages re-sent;
3. **stuck**: an active episode with a ready ``pending`` stage, or with every stage done but
   not finished, is advanced (a task that died between its record and its dispatch);
4. **webhooks**: a pending delivery past its next attempt time is re-sent;
5. **expired uploads**: an upload idle longer than ``upload_expiry_s`` is canceled and its
   parts and inputs deleted.

Only episodes of this process's plan are touched (:func:`services.orchestrator.drives`). A
re-sent stale run records a ``lease:expired`` event (the lost owner, its attempt, when its
lease ran out).

All changes are conditional updates, so passes running concurrently stay correct.
"""

from __future__ import annotations

import datetime as dt
import logging
from dataclasses import dataclass, field

from sqlalchemy import delete, func, select, update

from services import orchestrator
from services.context import ServiceContext
from services.models import (ACTIVE_STATES, CANCELED, PENDING, QUEUED, RUNNING, UPLOADING, Episode,
                             StageRun, UploadPart, WebhookDelivery, new_id, utcnow)
from services.storage import keys

log = logging.getLogger(__name__)


@dataclass
class ReconcileReport:
    """What one pass did (stage runs as ``episode/stage``)."""

    stale: list[str] = field(default_factory=list)
    lost: list[str] = field(default_factory=list)
    advanced: list[str] = field(default_factory=list)
    webhooks: list[int] = field(default_factory=list)
    expired: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"stale": self.stale, "lost": self.lost, "advanced": self.advanced,
                "webhooks": self.webhooks, "expired": self.expired}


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
    plans: dict[str, Episode | None] = {}

    def mine(episode_id: str) -> Episode | None:
        """The run's episode when this process drives it (its plan), else None."""
        if episode_id not in plans:
            ep = s.get(Episode, episode_id)
            plans[episode_id] = ep if ep is not None and orchestrator.drives(ctx, ep) else None
        return plans[episode_id]

    loss = _broker_lost(ctx)
    broker_lost = loss[0] if loss else None
    resent: dict[str, list[str]] = {}
    with ctx.db.session() as s:
        stale_q = select(StageRun).where(StageRun.status == RUNNING)
        if not startup:
            stale_q = stale_q.where(StageRun.lease_expires_at < now)
        for run in s.scalars(stale_q.limit(limit)).all():
            ep = mine(run.episode_id)
            if ep is None:
                continue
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
                expired = run.lease_expires_at
                orchestrator.record_event(s, ep, "lease:expired", stage=run.stage, detail={
                    "owner": run.lease_owner, "attempt": run.attempt, "startup": startup,
                    "lease_expired_at": None if expired is None else expired.isoformat() + "Z",
                    "last_heartbeat_at": None if run.heartbeat_at is None else run.heartbeat_at.isoformat() + "Z",
                    "resent_as": mid})
                log.warning("reconciler: lease of %s on %s/%s expired; re-sent", run.lease_owner,
                            run.episode_id, run.stage)
        for run in s.scalars(select(StageRun).where(StageRun.status == QUEUED).limit(limit)).all():
            ep_state = s.scalar(select(Episode.state).where(Episode.id == run.episode_id))
            if ep_state not in ACTIVE_STATES:
                s.execute(update(StageRun).where(StageRun.id == run.id, StageRun.status == QUEUED)
                          .values(status=CANCELED, message=f"episode {ep_state}")
                          .execution_options(synchronize_session=False))
                continue
            if mine(run.episode_id) is None:
                continue
            wait = ctx.settings.resend_after_s * 2.0 ** min(max(0, run.dispatch_count - 1), 4)
            due = (startup or broker_lost is not None or run.dispatched_at is None
                   or run.dispatched_at + dt.timedelta(seconds=wait) < now)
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
                if broker_lost is not None:
                    resent.setdefault(run.episode_id, []).append(run.stage)
        if loss and loss[1]:  # a certain loss is recorded on each episode it touched
            for episode_id, stages in resent.items():
                orchestrator.record_event(s, mine(episode_id), "broker:resent",
                                          detail={"reason": broker_lost, "resent": sorted(stages)})
        if broker_lost is not None:
            log.warning("reconciler: %s; re-sent %d queued runs", broker_lost, sum(map(len, resent.values())))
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
    rep.expired = expire_uploads(ctx, now, limit)
    if rep.stale or rep.lost or rep.advanced or rep.expired:
        log.info("reconciler: %s", rep.to_dict())
    return rep


def _broker_lost(ctx: ServiceContext) -> tuple[str, bool] | None:
    """The dispatcher's reason to believe messages were lost, if it can tell (see the module
    docstring); None when it cannot or the broker does not answer now (the sends of this pass
    fail then, and a later pass looks again)."""
    check = getattr(ctx.dispatcher, "broker_lost", None)
    if check is None:
        return None
    try:
        return check()
    except Exception as e:
        log.warning("reconciler: the broker does not answer (%s: %s)", type(e).__name__, e)
        return None


def expire_uploads(ctx: ServiceContext, now: dt.datetime, limit: int = 500) -> list[str]:
    """Cancel uploads idle longer than ``upload_expiry_s`` (no init, part or input since) and
    delete what they received; an event records each."""
    cutoff = now - dt.timedelta(seconds=ctx.settings.upload_expiry_s)
    done = []
    with ctx.db.session() as s:
        idle = list(s.scalars(select(Episode).where(Episode.state == UPLOADING, Episode.updated_at < cutoff)
                              .limit(limit)))
        for ep in idle:
            received = int(s.scalar(select(func.coalesce(func.sum(UploadPart.size_bytes), 0))
                                    .where(UploadPart.episode_id == ep.id)) or 0)
            if orchestrator.set_state(s, ep, CANCELED, (UPLOADING,), finished_at=now, last_error={
                    "stage": "upload", "kind": "expired",
                    "message": f"upload idle for more than {ctx.settings.upload_expiry_s:.0f} s; "
                               "canceled and its parts deleted"}):
                s.execute(delete(UploadPart).where(UploadPart.episode_id == ep.id))
                orchestrator.record_event(s, ep, "upload:expired", stage="upload",
                                          detail={"bytes_deleted": received, "inputs": sorted(ep.inputs or {})})
                done.append(ep.id)
    for eid in done:
        try:
            ctx.store.delete_prefix(keys.parts_prefix(eid))
            ctx.store.delete_prefix(keys.inputs_prefix(eid))
        except Exception:  # the rows are gone; a later sweep of the store finds the objects
            log.warning("deleting the parts of expired upload %s failed", eid, exc_info=True)
    return done
