"""The fleet on real servers: PostgreSQL, Redis (Celery broker), SeaweedFS (S3) and real
``megovista worker`` / ``megovista beat`` processes; the API in this process over the same
settings (it only records intent and sends messages)."""

from __future__ import annotations

import io
import signal
import uuid
import zipfile
from pathlib import Path
from typing import Iterator

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from benchmarks.localfleet import FleetProcess, LocalFleet
from services.api import create_app
from services.auth import create_api_key
from services.broker import CeleryDispatcher
from services.context import ServiceContext, build_context
from services.models import Event, StageRun
from services.settings import ServiceSettings
from services.storage import keys
from tests.services.graph_for_tests import GRAPH_PATH
from tests.services.helpers import episode, upload, wait_for, wait_state

DONE = ("published", "failed", "qc_failed", "canceled")


class Fleet:
    def __init__(self, ctx: ServiceContext, fleet: LocalFleet) -> None:
        self.ctx, self.fleet = ctx, fleet
        self.client = TestClient(create_app(ctx))
        self.worker: FleetProcess | None = None
        self.key_a, _ = create_api_key(ctx.db, "fleet-a", "upload,read,review")
        self.key_b, _ = create_api_key(ctx.db, "fleet-b", "upload,read,review")

    def start_worker(self) -> FleetProcess:
        self.worker = self.fleet.start_worker(f"w{uuid.uuid4().hex[:6]}")
        self.fleet.wait_ready(self.worker)
        return self.worker

    def h(self, key: str) -> dict:
        return {"Authorization": f"Bearer {key}"}


@pytest.fixture(scope="module")
def fleet(pg_url: str, redis_broker: tuple[str, str], s3_endpoint: str,
          tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    from benchmarks import devservers as dv

    broker, prefix = redis_broker
    bucket = f"megovista-fleet-{uuid.uuid4().hex[:8]}"
    work = tmp_path_factory.mktemp("fleet")
    settings = ServiceSettings(
        database_url=pg_url, store_url=f"s3://{bucket}/svc", s3_endpoint_url=s3_endpoint,
        s3_access_key="megovista", s3_secret_key="megovista", broker_url=broker, redis_key_prefix=prefix,
        graph=GRAPH_PATH, heartbeat_s=0.3, lease_ttl_s=3.0, reconcile_interval_s=1.0, resend_after_s=30.0,
        retry_backoff_s=0.5, visibility_timeout_s=3600, work_dir=work / "api",
        metrics_token="fleet-metrics-token")
    ctx = build_context(settings, CeleryDispatcher.for_settings, create_bucket=True)
    local = LocalFleet(settings.with_(work_dir=work / "workers"), work / "logs")
    f = Fleet(ctx, local)
    try:
        local.wait_ready(local.start_beat(), marker="beat: Starting")
        f.start_worker()
        yield f
    finally:  # the processes' logs stay in the fleet's temporary folder (pytest keeps the last runs)
        local.stop_all()
        ctx.close()
        dv.delete_bucket(s3_endpoint, bucket)


def _runs(f: Fleet, eid: str) -> dict[str, StageRun]:
    with f.ctx.db.session() as s:
        return {r.stage: r for r in s.scalars(select(StageRun).where(StageRun.episode_id == eid))}


def _count_events(f: Fleet, eid: str, kind: str) -> int:
    with f.ctx.db.session() as s:
        return int(s.scalar(select(func.count()).select_from(Event)
                            .where(Event.episode_id == eid, Event.kind == kind)))


def test_parts_out_of_order_with_a_resent_part_reach_published(fleet: Fleet, recording: Path) -> None:
    eid, r = upload(fleet.client, fleet.key_a, recording, parts=3, order=[3, 1, 2], resend=[1])
    assert r.status_code == 202, r.text
    e = wait_state(fleet.client, fleet.key_a, eid, DONE, timeout_s=60)
    assert e["state"] == "published", e
    assert e["publish_count"] == 1 and e["qc"]["verdict"] == "pass"
    assert all(s["status"] == "succeeded" for s in e["stages"])
    # the artifacts are in S3 under their deterministic keys, manifest included
    for s in e["stages"]:
        assert s["artifact_key"] == keys.artifact_prefix(eid, s["name"], s["input_hash"])
        assert fleet.ctx.store.exists(keys.manifest_key(s["artifact_key"]))
    assert fleet.ctx.store.exists(keys.recording_key(eid))
    assert fleet.ctx.store.list(keys.parts_prefix(eid)) == []  # parts removed after commit
    z = zipfile.ZipFile(io.BytesIO(fleet.client.get(f"/v1/episodes/{eid}/labels", headers=fleet.h(fleet.key_a)).content))
    assert "qc.json" in z.namelist() and "brightness.csv" in z.namelist()
    # a real worker process ran it: the lease owner is not this process
    owners = {r.lease_owner.split(":")[1] for r in _runs(fleet, eid).values()}
    import os

    assert str(os.getpid()) not in owners
    ready = fleet.client.get("/readyz").json()
    assert ready["ready"], ready
    assert fleet.client.get("/metrics").status_code == 401
    m = fleet.client.get("/metrics", headers=fleet.h("fleet-metrics-token")).text
    assert 'megovista_queue_depth{queue="brightness"}' in m


def test_same_file_again_is_not_reprocessed(fleet: Fleet, recording: Path) -> None:
    first, _ = upload(fleet.client, fleet.key_b, recording, parts=2)
    wait_state(fleet.client, fleet.key_b, first, DONE)
    second, r = upload(fleet.client, fleet.key_b, recording, parts=5, order=[5, 4, 3, 2, 1])
    assert r.status_code == 200 and r.json()["deduplicated"] is True and r.json()["duplicate_of"] == first
    assert _runs(fleet, second) == {}
    assert not fleet.ctx.store.exists(keys.recording_key(second))
    assert episode(fleet.client, fleet.key_b, second)["state"] == "published"


def test_corrupt_file_fails_at_commit(fleet: Fleet, recording: Path, tmp_path: Path) -> None:
    data = bytearray(recording.read_bytes())
    data[8:64] = b"\xff" * 56  # the header and first records are gone
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(data))
    eid, r = upload(fleet.client, fleet.key_a, bad, parts=2)
    assert r.status_code == 422, r.text
    d = r.json()["detail"]
    assert d["message"] and d["text"]
    e = episode(fleet.client, fleet.key_a, eid)
    assert e["state"] == "failed" and e["last_error"]["stage"] == "upload" and e["stages"] == []
    assert _runs(fleet, eid) == {}  # nothing was queued


def test_cross_project_reads_are_404(fleet: Fleet, recording: Path) -> None:
    eid, _ = upload(fleet.client, fleet.key_a, recording, parts=1, name="a-only",
                    params={"qc": {"gates": {"max_gravity_error": 2.0}}})
    wait_state(fleet.client, fleet.key_a, eid, DONE)
    for path in (f"/v1/episodes/{eid}", f"/v1/episodes/{eid}/labels", f"/v1/episodes/{eid}/qc",
                 f"/v1/episodes/{eid}/parts"):
        r = fleet.client.get(path, headers=fleet.h(fleet.key_b))
        assert r.status_code == 404, (path, r.status_code, r.text)
    names = [x["name"] for x in fleet.client.get("/v1/episodes?limit=500", headers=fleet.h(fleet.key_b)).json()["items"]]
    assert "a-only" not in names


def test_restart_from_stage_reuses_artifacts(fleet: Fleet, recording: Path) -> None:
    eid, _ = upload(fleet.client, fleet.key_a, recording, parts=2,
                    params={"qc": {"gates": {"max_gravity_error": 3.0}}})
    assert wait_state(fleet.client, fleet.key_a, eid, DONE)["state"] == "published"
    before = _runs(fleet, eid)
    objects_before = set(fleet.ctx.store.list(keys.episode_prefix(eid)))
    r = fleet.client.post(f"/v1/episodes/{eid}/restart?from_stage=motion",
                          json={"params": {"qc": {"gates": {"min_frames": 3}}}}, headers=fleet.h(fleet.key_a))
    assert r.status_code == 202, r.text
    e = wait_for(lambda: episode(fleet.client, fleet.key_a, eid),
                 lambda e: e["state"] in DONE and e["publish_count"] == 2, 60)
    assert e["state"] == "published"
    after = _runs(fleet, eid)
    for n in ("ingest", "brightness", "imu"):  # before the restart point: untouched
        assert after[n].attempt == before[n].attempt == 1 and after[n].finished_at == before[n].finished_at
    assert after["motion"].reused and after["motion"].input_hash == before["motion"].input_hash
    assert not after["qc"].reused and after["qc"].input_hash != before["qc"].input_hash  # new params
    new = set(fleet.ctx.store.list(keys.episode_prefix(eid))) - objects_before
    assert {k.split("/")[2] for k in new} <= {"qc", "labels"}  # nothing else was recomputed


def test_killed_worker_task_is_picked_up_and_published_once(fleet: Fleet, recording: Path) -> None:
    eid, _ = upload(fleet.client, fleet.key_a, recording, parts=1,
                    params={"brightness": {"hold_s": 4.0}, "qc": {"gates": {"max_gravity_error": 4.0}}})
    wait_for(lambda: episode(fleet.client, fleet.key_a, eid),
             lambda e: any(s["name"] == "brightness" and s["message"] == "holding" for s in e["stages"]), 60)
    victim = fleet.worker
    victim.kill(signal.SIGKILL)  # the whole worker (parent and pool child), mid-stage
    lost = _runs(fleet, eid)["brightness"]
    assert lost.status == "running" and lost.attempt == 1
    fleet.start_worker()  # another machine of the fleet
    e = wait_state(fleet.client, fleet.key_a, eid, DONE, timeout_s=90)
    assert e["state"] == "published", e
    runs = _runs(fleet, eid)
    assert runs["brightness"].attempt == 2 and runs["brightness"].lease_owner != lost.lease_owner
    assert e["publish_count"] == 1 and _count_events(fleet, eid, "state:published") == 1
    # a late duplicate of the lost message finds the run done and changes nothing
    fleet.ctx.dispatcher.send_stage(eid, "brightness", uuid.uuid4().hex)
    fleet.ctx.dispatcher.send_stage(eid, "qc", uuid.uuid4().hex)
    wait_for(lambda: fleet.ctx.dispatcher.queue_depths(), lambda d: d["brightness"] == 0 and d["qc"] == 0, 30)
    import time

    time.sleep(1.5)
    assert _runs(fleet, eid)["brightness"].attempt == 2 and _runs(fleet, eid)["qc"].attempt == 1
    assert episode(fleet.client, fleet.key_a, eid)["publish_count"] == 1
    assert _count_events(fleet, eid, "state:published") == 1
