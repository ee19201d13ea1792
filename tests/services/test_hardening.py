"""Issue 16, on the embedded stack (SQLite, the folder store, in-process workers): deduplication
never crosses plans or gates, a duplicate's times, cancel latency, lease-expiry events and
``/readyz``, no internals in responses, ``/metrics`` access, limits (size, quotas, expiry, rate),
Celery task registration, and throughput counted in episodes."""

from __future__ import annotations

import datetime as dt
import json
import time
import warnings
from pathlib import Path
from typing import Iterator

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, update

from services import orchestrator, uploads
from services.api import create_app
from services.auth import create_api_key
from services.context import build_context
from services.db import REPO_ROOT, upgrade
from services.embedded import start_embedded
from services.executor import Outcome, execute_stage
from services.models import Episode, Event, QcResult, StageRun, utcnow
from services.reconciler import reconcile
from services.storage import keys
from tests.services.conftest import embedded_settings
from tests.services.helpers import episode, upload, wait_for, wait_state
from tests.services.test_leases_reconciler import Outbox

DONE = ("published", "failed", "qc_failed", "canceled")


class Svc:
    def __init__(self, data_dir: Path, **over) -> None:
        self.ctx, self.rec = start_embedded(embedded_settings(data_dir, **over))
        self.client = TestClient(create_app(self.ctx))
        self.key, _ = create_api_key(self.ctx.db, "proj-a", "upload,read")
        self.admin, _ = create_api_key(self.ctx.db, "proj-a", "admin")

    def h(self, key: str | None = None) -> dict:
        return {"Authorization": f"Bearer {key or self.key}"}

    def close(self) -> None:
        self.rec.stop()
        self.ctx.close()


@pytest.fixture
def svc(work_dir: Path) -> Iterator[Svc]:
    s = Svc(work_dir)
    yield s
    s.close()


def _events(ctx, eid: str, kind: str | None = None) -> list[Event]:
    with ctx.db.session() as s:
        q = select(Event).where(Event.episode_id == eid)
        if kind:
            q = q.where(Event.kind == kind)
        return list(s.scalars(q.order_by(Event.id)))


# --- deduplication and plans ------------------------------------------------------------------

def _commit(ctx, recording: Path, project: str = "p") -> str:
    ep, _ = uploads.create_episode(ctx, project, None, uploads.NewEpisode(name="x"))
    uploads.put_part(ctx, ep, 1, [recording.read_bytes()])
    e, original = uploads.commit(ctx, ep)
    return e.id


def _deliver(ctx, box: Outbox, skip: tuple[str, ...] = ()) -> None:
    held = []
    while box.stages:
        for eid, stage, mid in box.take():
            if stage in skip:
                held.append((eid, stage, mid))
                continue
            execute_stage(ctx, eid, stage, owner="t")
    box.stages.extend(held)


def test_an_ungated_deployment_never_finishes_or_deduplicates_a_gated_episode(work_dir: Path,
                                                                               recording: Path) -> None:
    """Two deployments over one database and store: head-only and ungated, and the full,
    QC-gated plan. The gated upload of the same file is processed on its own and published
    only after its qc stage passed, however often the ungated process reconciles."""
    ungated_settings = embedded_settings(work_dir, stages=("ingest", "brightness"), allow_ungated_publish=True)
    upgrade(ungated_settings.database_url)
    box_u, box_f = Outbox(), Outbox()
    ungated = build_context(ungated_settings, box_u)
    full = build_context(embedded_settings(work_dir), box_f)
    try:
        first = _commit(ungated, recording)
        _deliver(ungated, box_u)
        with ungated.db.session() as s:
            assert s.get(Episode, first).state == "published"
        second = _commit(full, recording)
        with full.db.session() as s:
            ep = s.get(Episode, second)
            assert ep.duplicate_of is None and ep.state == "queued"
            assert ep.plan == ["ingest", "brightness", "imu", "motion", "qc"]
        _deliver(full, box_f, skip=("qc",))  # everything but qc has run
        for _ in range(3):  # the ungated deployment's reconciler passes over the shared database
            reconcile(ungated)
            reconcile(ungated, startup=True)
            assert orchestrator.advance(ungated, second) == []
            assert orchestrator.finish(ungated, second) is None
            _deliver(ungated, box_u)
        with full.db.session() as s:
            assert s.get(Episode, second).state == "running"  # not published without its qc
            assert s.get(QcResult, second) is None
        _deliver(full, box_f)
        with full.db.session() as s:
            ep = s.get(Episode, second)
            assert ep.state == "published" and ep.publish_count == 1
            assert s.get(QcResult, second).verdict == "pass"
        # a third upload on the full plan points at the gated episode, never the ungated one
        third = _commit(full, recording)
        with full.db.session() as s:
            assert s.get(Episode, third).duplicate_of == second
        # and a restart on the ungated deployment cannot drop the qc gate
        with pytest.raises(orchestrator.Conflict):
            orchestrator.restart(ungated, second, "brightness")
    finally:
        ungated.close()
        full.close()


def test_two_running_services_with_different_plans_over_one_database(work_dir: Path, recording: Path) -> None:
    """The same, with both embedded services running (workers and reconcilers) over the HTTP API."""
    ungated = Svc(work_dir, stages=("ingest", "brightness"), allow_ungated_publish=True)
    full = Svc(work_dir)
    try:
        key_u, _ = create_api_key(ungated.ctx.db, "shared", "upload,read")
        first, r = upload(ungated.client, key_u, recording, parts=1)
        assert wait_state(ungated.client, key_u, first, DONE)["state"] == "published"
        second, r = upload(full.client, key_u, recording, parts=1, params={"brightness": {"hold_s": 1.5}})
        assert r.status_code == 202 and r.json()["deduplicated"] is False, r.text
        e = wait_state(full.client, key_u, second, DONE)
        assert e["state"] == "published" and e["qc"]["verdict"] == "pass"
        kinds = [(x.kind, x.stage) for x in _events(full.ctx, second)]
        assert kinds.index(("stage:succeeded", "qc")) < kinds.index(("state:published", None))
        assert e["publish_count"] == 1
    finally:
        full.close()
        ungated.close()


def test_a_duplicate_shows_its_own_commit_time(svc: Svc, recording: Path) -> None:
    first, _ = upload(svc.client, svc.key, recording, parts=1)
    orig = wait_state(svc.client, svc.key, first, DONE)
    time.sleep(0.05)
    second, r = upload(svc.client, svc.key, recording, parts=2)
    dup = r.json()
    assert dup["deduplicated"] and dup["duplicate_of"] == first
    assert dup["created_at"] > orig["committed_at"]
    assert dup["committed_at"] >= dup["created_at"]
    assert dup["finished_at"] >= dup["committed_at"] and dup["published_at"] >= dup["committed_at"]
    assert episode(svc.client, svc.key, first)["committed_at"] == orig["committed_at"]


# --- cancel, lost workers, readiness -----------------------------------------------------------

def test_cancel_stops_a_running_stage_within_about_a_second(work_dir: Path, recording: Path) -> None:
    s = Svc(work_dir, heartbeat_s=20.0, lease_ttl_s=60.0)  # a heartbeat far too slow to notice
    try:
        eid, _ = upload(s.client, s.key, recording, parts=1, params={"brightness": {"hold_s": 60}})
        wait_for(lambda: episode(s.client, s.key, eid),
                 lambda e: any(x["name"] == "brightness" and x["message"] == "holding" for x in e["stages"]), 30)
        t0 = time.monotonic()
        assert s.client.post(f"/v1/episodes/{eid}/cancel", headers=s.h()).status_code == 200
        wait_for(lambda: episode(s.client, s.key, eid),
                 lambda e: {x["name"]: x["status"] for x in e["stages"]}["brightness"] == "canceled", 4)
        assert time.monotonic() - t0 < 4
    finally:
        s.close()


def test_an_expired_lease_is_an_event_and_readyz_reports_stale_runs(work_dir: Path, recording: Path) -> None:
    settings = embedded_settings(work_dir)
    upgrade(settings.database_url)
    box = Outbox()
    ctx = build_context(settings, box)
    client = TestClient(create_app(ctx))
    try:
        eid = _commit(ctx, recording)
        box.take()
        from services.executor import _lease

        with ctx.db.session() as s:
            run_id = s.scalar(select(StageRun.id).where(StageRun.episode_id == eid, StageRun.stage == "ingest"))
        assert _lease(ctx, run_id, "killed-worker:1") is not None
        ready = client.get("/readyz").json()
        assert ready["stale_runs"] == 0 and ready["reconciler"] == "ok"
        with ctx.db.session() as s:  # the worker died a while ago: its lease ran out
            s.execute(update(StageRun).where(StageRun.id == run_id)
                      .values(lease_expires_at=utcnow() - dt.timedelta(seconds=30)))
        ready = client.get("/readyz").json()
        assert ready["stale_runs"] == 1 and ready["oldest_stale_s"] >= 29 and ready["reconciler"] == "behind"
        rep = reconcile(ctx)
        assert rep.stale == [f"{eid}/ingest"]
        ev = _events(ctx, eid, "lease:expired")
        assert len(ev) == 1 and ev[0].stage == "ingest" and ev[0].detail["owner"] == "killed-worker:1"
        assert ev[0].detail["attempt"] == 1 and ev[0].detail["resent_as"] == box.stages[0][2]
        assert client.get("/readyz").json()["stale_runs"] == 0
    finally:
        ctx.close()


def test_default_timings_recover_a_lost_run_within_a_minute() -> None:
    from services.settings import ServiceSettings

    st = ServiceSettings()
    assert st.lease_ttl_s + st.reconcile_interval_s <= 45 and st.heartbeat_s <= st.lease_ttl_s / 5
    assert st.worker_reconcile and st.cancel_check_s <= 1.0


# --- internals ---------------------------------------------------------------------------------

def _no_internals(text: str) -> None:
    import tempfile

    for bad in ("Traceback", 'File "', str(REPO_ROOT), tempfile.gettempdir(), "site-packages", ".py\""):
        assert bad not in text, (bad, text[:2000])


def test_no_traceback_or_local_path_in_any_response(svc: Svc, recording: Path) -> None:
    eid, _ = upload(svc.client, svc.key, recording, parts=1, params={"brightness": {"fail": "crash"}})
    e = wait_state(svc.client, svc.key, eid, DONE)
    assert e["state"] == "failed" and e["last_error"]["stage"] == "brightness"
    assert e["last_error"]["kind"] == "internal" and "KeyError" in e["last_error"]["message"]
    for path in (f"/v1/episodes/{eid}", "/v1/episodes", f"/v1/episodes/{eid}/qc", "/v1/qc/summary"):
        _no_internals(svc.client.get(path, headers=svc.h()).text)
    st = {x["name"]: x for x in e["stages"]}["brightness"]
    assert set(st["error"]) <= {"stage", "kind", "message", "topic", "field", "rule"}
    # the server keeps the details: an events row with the traceback
    crashed = _events(svc.ctx, eid, "stage:crashed")
    assert len(crashed) == 1 and "Traceback" in crashed[0].detail["traceback"]
    assert "_buggy_helper" in crashed[0].detail["traceback"]


def test_a_full_scratch_disk_is_retried_then_fails_visibly_without_paths(work_dir: Path, recording: Path) -> None:
    s = Svc(work_dir, max_attempts=2)
    try:
        eid, _ = upload(s.client, s.key, recording, parts=1, params={"brightness": {"fail": "nospace"}})
        e = wait_state(s.client, s.key, eid, DONE)
        assert e["state"] == "failed" and e["last_error"]["stage"] == "brightness"
        assert e["last_error"]["kind"] == "transient"
        assert "No space left on device" in e["last_error"]["message"]
        _no_internals(s.client.get(f"/v1/episodes/{eid}", headers=s.h()).text)
        assert len(_events(s.ctx, eid, "stage:retry")) == 1  # attempt 1 retried, attempt 2 failed
        assert e["publish_count"] == 0
    finally:
        s.close()


def test_metrics_need_the_metrics_token_or_an_admin_key(work_dir: Path, recording: Path) -> None:
    s = Svc(work_dir, metrics_token="scrape-token-123")
    try:
        other_admin, _ = create_api_key(s.ctx.db, "proj-b", "admin")
        eid, _ = upload(s.client, s.key, recording, parts=1)
        wait_state(s.client, s.key, eid, DONE)
        assert s.client.get("/metrics").status_code == 401
        assert s.client.get("/metrics", headers=s.h("wrong-token")).status_code == 401
        assert s.client.get("/metrics", headers=s.h(s.key)).status_code == 403  # upload,read
        fleet = s.client.get("/metrics", headers=s.h("scrape-token-123"))
        assert fleet.status_code == 200 and 'megovista_episodes{state="published"} 1.0' in fleet.text
        assert "megovista_queue_depth" in fleet.text
        mine = s.client.get("/metrics", headers=s.h(s.admin)).text
        assert 'megovista_episodes{state="published"} 1.0' in mine and "megovista_queue_depth" not in mine
        theirs = s.client.get("/metrics", headers={"X-API-Key": other_admin}).text
        assert 'megovista_episodes{state="published"}' not in theirs
        assert 'stage="ingest"' not in theirs
    finally:
        s.close()


# --- limits ------------------------------------------------------------------------------------

def test_a_200_gib_upload_is_refused_by_default(svc: Svc) -> None:
    r = svc.client.post("/v1/episodes", json={"size_bytes": 200 * 1024 ** 3}, headers=svc.h())
    assert r.status_code == 422 and r.json()["detail"]["field"] == "size_bytes"
    assert svc.ctx.settings.max_upload_bytes == 20 * 1024 ** 3
    r = svc.client.post("/v1/episodes", json={"size_bytes": 100}, headers=svc.h())
    eid = r.json()["id"]
    r = svc.client.put(f"/v1/episodes/{eid}/parts/1", content=b"x" * 101, headers=svc.h())
    assert r.status_code == 422 and r.json()["detail"]["rule"] == "size_bytes"


def test_project_quotas_answer_429_with_retry_after(work_dir: Path) -> None:
    s = Svc(work_dir, project_max_uploading=2, project_max_upload_bytes=1000)
    try:
        a = s.client.post("/v1/episodes", json={"size_bytes": 600}, headers=s.h())
        assert a.status_code == 201
        r = s.client.post("/v1/episodes", json={"size_bytes": 600}, headers=s.h())
        assert r.status_code == 429 and int(r.headers["Retry-After"]) >= 1
        assert r.json()["detail"]["rule"] == "project_max_upload_bytes"
        b = s.client.post("/v1/episodes", json={}, headers=s.h())  # undeclared size
        assert b.status_code == 201
        r = s.client.post("/v1/episodes", json={}, headers=s.h())
        assert r.status_code == 429 and r.json()["detail"]["rule"] == "project_max_uploading"
        # an undeclared upload is held to what is left of the project's bytes (1000 - 600)
        r = s.client.put(f"/v1/episodes/{b.json()['id']}/parts/1", content=b"x" * 401, headers=s.h())
        assert r.status_code == 429 and r.json()["detail"]["rule"] == "project_max_upload_bytes"
        assert s.client.put(f"/v1/episodes/{b.json()['id']}/parts/1", content=b"x" * 400,
                            headers=s.h()).status_code == 200
        # another project has its own quota
        other, _ = create_api_key(s.ctx.db, "proj-c", "upload")
        assert s.client.post("/v1/episodes", json={"size_bytes": 600}, headers=s.h(other)).status_code == 201
        # canceling one frees the slot
        assert s.client.post(f"/v1/episodes/{a.json()['id']}/cancel", headers=s.h()).status_code == 200
        assert s.client.post("/v1/episodes", json={"size_bytes": 100}, headers=s.h()).status_code == 201
    finally:
        s.close()


def test_an_idle_upload_expires_and_its_parts_are_deleted(work_dir: Path) -> None:
    s = Svc(work_dir, upload_expiry_s=1.0)
    try:
        eid = s.client.post("/v1/episodes", json={}, headers=s.h()).json()["id"]
        assert s.client.put(f"/v1/episodes/{eid}/parts/1", content=b"abc", headers=s.h()).status_code == 200
        assert s.ctx.store.list(keys.parts_prefix(eid))
        e = wait_state(s.client, s.key, eid, ("canceled",), timeout_s=10)
        assert e["last_error"]["kind"] == "expired" and e["last_error"]["stage"] == "upload"
        assert s.ctx.store.list(keys.parts_prefix(eid)) == []
        assert s.client.get(f"/v1/episodes/{eid}/parts", headers=s.h()).json() == []
        assert len(_events(s.ctx, eid, "upload:expired")) == 1
        assert s.client.put(f"/v1/episodes/{eid}/parts/2", content=b"d", headers=s.h()).status_code == 409
    finally:
        s.close()


def test_each_key_is_rate_limited_with_retry_after(work_dir: Path) -> None:
    s = Svc(work_dir, rate_limit_per_s=2.0, rate_limit_burst=5)
    try:
        codes = [s.client.get("/v1/episodes", headers=s.h()).status_code for _ in range(8)]
        assert codes[:5] == [200] * 5 and 429 in codes[5:]
        r = s.client.get("/v1/episodes", headers=s.h())
        assert r.status_code == 429 and int(r.headers["Retry-After"]) >= 1
        other, _ = create_api_key(s.ctx.db, "proj-a", "read")  # another key has its own bucket
        assert s.client.get("/v1/episodes", headers=s.h(other)).status_code == 200
        time.sleep(1.1)
        assert s.client.get("/v1/episodes", headers=s.h()).status_code == 200
    finally:
        s.close()


# --- set-up traps and counts -------------------------------------------------------------------

def test_celery_tasks_are_registered_once_per_app() -> None:
    from services.context import plan_from_settings
    from services.settings import ServiceSettings
    from tests.services.graph_for_tests import GRAPH_PATH
    from workers.celery_app import make_celery

    st = ServiceSettings(broker_url="redis://127.0.0.1:6379/15", graph=GRAPH_PATH)
    plan = plan_from_settings(st)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # DuplicateTaskNameWarning included
        a = make_celery(st, plan)
        a.finalize()
        b = make_celery(st.with_(redis_key_prefix="other:"), plan)
        b.finalize()
    for name in ("megovista.reconcile", "megovista.stage.qc"):
        assert b.tasks[name] is not a.tasks[name] and b.tasks[name].app is b


def test_qc_summary_throughput_counts_episodes_not_events(svc: Svc, recording: Path) -> None:
    eid, _ = upload(svc.client, svc.key, recording, parts=1, params={"brightness": {"fail": "input"}})
    assert wait_state(svc.client, svc.key, eid, DONE)["state"] == "failed"
    for _ in range(2):  # re-run, and it fails again
        r = svc.client.post(f"/v1/episodes/{eid}/restart?from_stage=brightness", headers=svc.h())
        assert r.status_code == 202, r.text
        wait_for(lambda: episode(svc.client, svc.key, eid), lambda e: e["state"] == "failed", 30)
    assert len(_events(svc.ctx, eid, "state:failed")) == 3
    summary = svc.client.get("/v1/qc/summary", headers=svc.h()).json()
    assert sum(b["failed"] for b in summary["throughput"]) == 1
    assert sum(b["queued"] for b in summary["throughput"]) == 1
    assert summary["by_state"] == {"failed": 1}
