"""Leases, fencing, exactly-once dispatch and the reconciler, step by step.

Messages go to an in-memory outbox the test delivers by hand (SQLite, the local store and the
real executor), so each interleaving of workers, crashes and duplicates is played exactly.
"""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import pytest
from sqlalchemy import select, update

from services import orchestrator, uploads
from services.context import build_context
from services.db import upgrade
from services.executor import Heartbeat, Outcome, _lease, _record, execute_stage
from services.models import Episode, StageRun, utcnow
from services.reconciler import reconcile
from tests.services.conftest import embedded_settings


class Outbox:
    """A dispatcher that keeps messages for the test to deliver."""

    def __init__(self) -> None:
        self.stages: list[tuple[str, str, str]] = []
        self.webhooks: list[int] = []

    def send_stage(self, episode_id, stage, message_id, countdown=0.0):
        self.stages.append((episode_id, stage, message_id))

    def send_webhook(self, delivery_id, countdown=0.0):
        self.webhooks.append(delivery_id)

    def revoke(self, ids):
        pass

    def queue_depths(self):
        return {"test": len(self.stages)}

    def ping(self):
        pass

    def take(self) -> list[tuple[str, str, str]]:
        out, self.stages = self.stages, []
        return out


@pytest.fixture
def env(work_dir: Path, recording: Path):
    settings = embedded_settings(work_dir, max_attempts=3)
    upgrade(settings.database_url)
    box = Outbox()
    ctx = build_context(settings, dispatcher=box)
    ep, _ = uploads.create_episode(ctx, "p", None, uploads.NewEpisode(name="x"))
    uploads.put_part(ctx, ep, 1, [recording.read_bytes()])
    uploads.commit(ctx, ep)
    yield ctx, box, ep.id
    ctx.close()


def _run(ctx, eid, stage) -> StageRun:
    with ctx.db.session() as s:
        return s.scalar(select(StageRun).where(StageRun.episode_id == eid, StageRun.stage == stage))


def _deliver_all(ctx, box) -> list[tuple[str, Outcome]]:
    done = []
    while box.stages:
        for eid, stage, _ in box.take():
            done.append((stage, execute_stage(ctx, eid, stage, owner="t").outcome))
    return done


def test_each_stage_is_dispatched_once_however_often_advance_runs(env) -> None:
    ctx, box, eid = env
    assert [m[1] for m in box.stages] == ["ingest"]
    for _ in range(3):
        assert orchestrator.advance(ctx, eid) == []
    assert [m[1] for m in box.stages] == ["ingest"]
    outcomes = _deliver_all(ctx, box)
    assert sorted(s for s, _ in outcomes) == ["brightness", "imu", "ingest", "motion", "qc"]
    assert all(o == Outcome.SUCCEEDED for _, o in outcomes)
    with ctx.db.session() as s:
        ep = s.get(Episode, eid)
        assert ep.state == "published" and ep.publish_count == 1
    # duplicates of every message change nothing
    for stage in ctx.plan.stages:
        assert execute_stage(ctx, eid, stage).outcome == Outcome.NOOP
    orchestrator.finish(ctx, eid)
    with ctx.db.session() as s:
        assert s.get(Episode, eid).publish_count == 1


def test_a_publisher_overtaken_by_a_restart_publishes_nothing(env, monkeypatch) -> None:
    """A second publisher of the first run (a duplicate finish) still assembling when a restart
    resets the runs stores no labels and changes no state; the restarted run publishes its own."""
    from services.models import ACTIVE_STATES
    from services.storage import keys

    ctx, box, eid = env
    _deliver_all(ctx, box)
    labels = keys.labels_prefix(eid)
    first = {k: ctx.store.get_bytes(k) for k in ctx.store.list(labels)}
    qc_before = _run(ctx, eid, "qc").input_hash
    download, restarted = ctx.store.download_folder, []

    def restart_meanwhile(prefix, folder):
        if not restarted:
            restarted.append(orchestrator.restart(ctx, eid, "motion", {"qc": {"gates": {"min_frames": 3}}}))
        return download(prefix, folder)

    monkeypatch.setattr(ctx.store, "download_folder", restart_meanwhile)
    assert orchestrator.publish(ctx, eid, allowed_from=ACTIVE_STATES) is None
    monkeypatch.undo()
    with ctx.db.session() as s:
        ep = s.get(Episode, eid)
        assert restarted and ep.state == "queued" and ep.publish_count == 1
    assert {k: ctx.store.get_bytes(k) for k in ctx.store.list(labels)} == first
    _deliver_all(ctx, box)
    with ctx.db.session() as s:
        ep = s.get(Episode, eid)
        assert ep.state == "published" and ep.publish_count == 2
    assert _run(ctx, eid, "qc").input_hash != qc_before


def test_a_leased_run_is_not_run_twice_and_a_lost_lease_records_nothing(env) -> None:
    ctx, box, eid = env
    box.take()
    run = _run(ctx, eid, "ingest")
    token = _lease(ctx, run.id, "worker-1")
    assert token is not None
    # a duplicate message while worker-1 holds a live lease
    assert execute_stage(ctx, eid, "ingest", owner="worker-2").outcome == Outcome.LEASED
    # worker-1 stops heartbeating; its lease expires; the reconciler re-sends the run
    later = utcnow() + dt.timedelta(seconds=ctx.settings.lease_ttl_s + 1)
    rep = reconcile(ctx, now=later)
    assert rep.stale == [f"{eid}/ingest"] and [m[1] for m in box.take()] == ["ingest"]
    assert _run(ctx, eid, "ingest").status == "queued"
    assert execute_stage(ctx, eid, "ingest", owner="worker-2").outcome == Outcome.SUCCEEDED
    # worker-1 wakes up: fenced by its old token, it can neither record nor heartbeat
    assert not _record(ctx, run.id, token, status="failed")
    hb = Heartbeat(ctx, run.id, token, eid)
    hb.beat()
    assert hb.abort == "lost"
    r = _run(ctx, eid, "ingest")
    assert r.status == "succeeded" and r.attempt == 2 and r.lease_owner == "worker-2"


def test_lost_queued_messages_are_re_sent_with_backoff(env) -> None:
    ctx, box, eid = env
    box.take()  # the ingest message is lost
    assert reconcile(ctx).lost == []  # not yet due
    t1 = utcnow() + dt.timedelta(seconds=ctx.settings.resend_after_s + 1)
    assert reconcile(ctx, now=t1).lost == [f"{eid}/ingest"]
    assert reconcile(ctx, now=t1 + dt.timedelta(seconds=1)).lost == []  # backs off
    assert _run(ctx, eid, "ingest").dispatch_count == 2
    assert [m[1] for m in box.take()] == ["ingest"]


def test_a_run_whose_workers_keep_dying_fails_after_max_attempts(env) -> None:
    ctx, box, eid = env
    box.take()
    run = _run(ctx, eid, "ingest")
    now = utcnow()
    for attempt in range(ctx.settings.max_attempts):
        assert _lease(ctx, run.id, f"dies-{attempt}") is not None
        now += dt.timedelta(seconds=ctx.settings.lease_ttl_s + 1)
        assert reconcile(ctx, now=now).stale == [f"{eid}/ingest"]  # its worker died
    box.take()
    assert execute_stage(ctx, eid, "ingest").outcome == Outcome.FAILED
    with ctx.db.session() as s:
        ep = s.get(Episode, eid)
        assert ep.state == "failed" and ep.last_error["stage"] == "ingest"
        assert ep.last_error["kind"] == "attempts"


def test_a_task_that_died_before_dispatching_its_successors_is_healed(env) -> None:
    ctx, box, eid = env
    box.take()
    assert execute_stage(ctx, eid, "ingest").outcome == Outcome.SUCCEEDED
    box.take()  # the successors' messages die with the worker that sent them ...
    with ctx.db.session() as s:  # ... or were never sent: pending with the dependency done
        s.execute(update(StageRun).where(StageRun.episode_id == eid, StageRun.stage.in_(("brightness", "imu")))
                  .values(status="pending"))
    rep = reconcile(ctx)
    assert sorted(rep.advanced) == [f"{eid}/brightness", f"{eid}/imu"]
    _deliver_all(ctx, box)
    with ctx.db.session() as s:
        assert s.get(Episode, eid).state == "published"


def test_a_send_the_broker_refuses_is_marked_unsent_and_the_next_pass_sends_it(env) -> None:
    """The broker down when a finished stage dispatches the next ones: the caller does not fail
    (its transaction committed), the runs lose their ``dispatched_at`` with a
    ``dispatch:failed`` event, and the reconciler's next pass — long before resend_after_s —
    sends them."""
    from services.models import Event

    ctx, box, eid = env
    assert _deliver_all(ctx, box) == [("ingest", Outcome.SUCCEEDED), ("brightness", Outcome.SUCCEEDED),
                                      ("imu", Outcome.SUCCEEDED), ("motion", Outcome.SUCCEEDED),
                                      ("qc", Outcome.SUCCEEDED)]
    orchestrator.restart(ctx, eid, "imu")
    box.take()
    with ctx.db.session() as s:  # as if imu's message had never been sent
        s.execute(update(StageRun).where(StageRun.episode_id == eid, StageRun.stage == "imu")
                  .values(status="pending"))
    refused = []

    def refuse(episode_id, stage, message_id, countdown=0.0):
        refused.append(stage)
        raise ConnectionError("Error 111 connecting to 127.0.0.1:6379. Connection refused.")

    box.send_stage = refuse
    try:
        assert orchestrator.advance(ctx, eid) == ["imu"]  # no exception for the caller
    finally:
        del box.send_stage
    assert refused == ["imu"]
    run = _run(ctx, eid, "imu")
    assert run.status == "queued" and run.dispatched_at is None
    with ctx.db.session() as s:
        ev = s.scalars(select(Event).where(Event.episode_id == eid, Event.kind == "dispatch:failed")).all()
        assert [(e.stage, e.detail["reason"]) for e in ev] == [("imu", "ConnectionError: the broker did not accept it")]
    assert reconcile(ctx).lost == [f"{eid}/imu"] and [m[1] for m in box.take()] == ["imu"]
