"""Faults on the real servers (PostgreSQL, Redis, SeaweedFS) with real ``megovista worker``
processes and **no beat**: a worker killed mid-stage is healed by the other workers' own
reconciler within a minute at the default timings; the object store unreachable for a while
(its SeaweedFS stopped and started again where it was) is retried and the episode completes;
``megovista serve`` creates a missing bucket or refuses to start naming it.

Each fault ends with: the episode published once and only after a QC pass (or failed with its
stage and reason), an event recording what happened, no labels lost.
Long variants: ``MEGOVISTA_FAULT_S3_OUTAGE_S=60``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from fastapi.testclient import TestClient
from sqlalchemy import select

from benchmarks import devservers as dv
from benchmarks.localfleet import LocalFleet
from services.api import create_app
from services.auth import create_api_key
from services.broker import CeleryDispatcher
from services.context import build_context
from services.db import upgrade
from services.models import Event, StageRun
from services.settings import ServiceSettings
from tests.services.graph_for_tests import GRAPH_PATH
from tests.services.helpers import episode, upload, wait_for, wait_state

DONE = ("published", "failed", "qc_failed", "canceled")


def _settings(pg: str, broker: str, prefix: str, endpoint: str, bucket: str, work: Path, **over) -> ServiceSettings:
    base = dict(database_url=pg, store_url=f"s3://{bucket}/svc", s3_endpoint_url=endpoint,
                s3_access_key="megovista", s3_secret_key="megovista", broker_url=broker,
                redis_key_prefix=prefix, graph=GRAPH_PATH, visibility_timeout_s=3600, work_dir=work / "api")
    base.update(over)
    return ServiceSettings(**base)


def _events(ctx, eid: str, kind: str) -> list[Event]:
    with ctx.db.session() as s:
        return list(s.scalars(select(Event).where(Event.episode_id == eid, Event.kind == kind).order_by(Event.id)))


def _runs(ctx, eid: str) -> dict[str, StageRun]:
    with ctx.db.session() as s:
        return {r.stage: r for r in s.scalars(select(StageRun).where(StageRun.episode_id == eid))}


def _ppid(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


def test_killed_worker_without_beat_recovers_within_a_minute_at_default_timings(
        pg_databases, redis_broker, s3_endpoint: str, tmp_path: Path, recording: Path) -> None:
    pg = pg_databases()
    upgrade(pg)
    broker, prefix = redis_broker
    bucket = f"megovista-kill-{uuid.uuid4().hex[:8]}"
    # the defaults: lease_ttl_s, heartbeat_s, reconcile_interval_s, worker_reconcile
    st = _settings(pg, broker, prefix + "kill:", s3_endpoint, bucket, tmp_path)
    assert (st.lease_ttl_s, st.heartbeat_s, st.reconcile_interval_s) == (30.0, 5.0, 10.0)
    ctx = build_context(st, CeleryDispatcher.for_settings, create_bucket=True)
    fleet = LocalFleet(st.with_(work_dir=tmp_path / "workers"), tmp_path / "logs")
    client = TestClient(create_app(ctx))
    key, _ = create_api_key(ctx.db, "kill", "upload,read")
    try:
        workers = [fleet.start_worker(f"w{i}-{uuid.uuid4().hex[:4]}") for i in range(2)]
        for w in workers:
            fleet.wait_ready(w)
        eid, r = upload(client, key, recording, parts=1,
                        params={"brightness": {"hold_s": 6.0}, "qc": {"gates": {"max_gravity_error": 4.0}}})
        assert r.status_code == 202, r.text
        wait_for(lambda: episode(client, key, eid),
                 lambda e: any(s["name"] == "brightness" and s["message"] == "holding" for s in e["stages"]), 60)
        run = _runs(ctx, eid)["brightness"]
        child = int(run.lease_owner.split(":")[1])
        victim = next(w for w in workers if w.process.pid in (child, _ppid(child)))
        t_kill = time.monotonic()
        victim.kill(signal.SIGKILL)  # parent and pool child, mid-stage; nobody runs beat
        e = wait_for(lambda: episode(client, key, eid),
                     lambda e: {s["name"]: s["attempt"] for s in e["stages"]}["brightness"] >= 2, 75, 0.5)
        recovered_s = time.monotonic() - t_kill
        assert recovered_s <= 60, recovered_s
        e = wait_state(client, key, eid, DONE, timeout_s=60)
        assert e["state"] == "published" and e["publish_count"] == 1 and e["qc"]["verdict"] == "pass"
        lost = _events(ctx, eid, "lease:expired")
        assert len(lost) == 1 and lost[0].stage == "brightness" and lost[0].detail["owner"] == run.lease_owner
        assert len(_events(ctx, eid, "state:published")) == 1
        assert client.get(f"/v1/episodes/{eid}/labels/qc.json", headers={"X-API-Key": key}).status_code == 200
        print(f"\nworker kill -> run re-leased after {recovered_s:.1f} s (no beat, default timings)")
        for w in fleet.processes:
            assert "DuplicateTaskNameWarning" not in w.log()
    finally:
        fleet.stop_all()
        ctx.close()
        dv.delete_bucket(s3_endpoint, bucket)


def test_object_store_unreachable_for_a_while_is_retried_and_the_episode_completes(
        pg_databases, redis_broker, tmp_path: Path, recording: Path) -> None:
    outage_s = float(os.environ.get("MEGOVISTA_FAULT_S3_OUTAGE_S", "12"))
    weed_dir = Path(tempfile.mkdtemp(prefix="megovista-weed-fault-"))
    server = dv.start_seaweedfs(weed_dir)  # this test's own server: it is stopped and restarted
    pg = pg_databases()
    upgrade(pg)
    broker, prefix = redis_broker
    bucket = f"megovista-s3down-{uuid.uuid4().hex[:8]}"
    # back-off 3 s doubling over 6 attempts: 3+6+12+24+48 s of retries outlast the outage
    st = _settings(pg, broker, prefix + "s3down:", server.endpoint, bucket, tmp_path, heartbeat_s=0.5,
                   lease_ttl_s=5.0, reconcile_interval_s=1.0, retry_backoff_s=3.0, max_attempts=6)
    ctx = build_context(st, CeleryDispatcher.for_settings, create_bucket=True)
    fleet = LocalFleet(st.with_(work_dir=tmp_path / "workers"), tmp_path / "logs")
    client = TestClient(create_app(ctx))
    key, _ = create_api_key(ctx.db, "s3down", "upload,read")
    try:
        fleet.wait_ready(fleet.start_worker(f"w-{uuid.uuid4().hex[:4]}"))
        eid, r = upload(client, key, recording, parts=1, params={"brightness": {"hold_s": 2.0}})
        assert r.status_code == 202, r.text
        wait_for(lambda: episode(client, key, eid),
                 lambda e: any(s["name"] == "brightness" and s["message"] == "holding" for s in e["stages"]), 60)
        server.stop()  # S3 gone while brightness holds: its upload (and what follows) fails
        t_down = time.monotonic()
        r = client.get("/readyz")
        assert r.status_code == 503 and r.json()["checks"]["store"].startswith("error")
        assert client.get(f"/v1/episodes/{eid}", headers={"X-API-Key": key}).status_code == 200  # DB still answers
        time.sleep(max(0.0, outage_s - (time.monotonic() - t_down)))
        server = dv.start_seaweedfs(weed_dir, ports=server.ports)
        e = wait_state(client, key, eid, DONE, timeout_s=150)
        assert e["state"] == "published" and e["publish_count"] == 1 and e["qc"]["verdict"] == "pass", e
        retries = _events(ctx, eid, "stage:retry")
        assert retries and all("object store" in x.detail["reason"] or "Errno" in x.detail["reason"]
                               for x in retries), [x.detail for x in retries]
        labels = client.get(f"/v1/episodes/{eid}/label-files", headers={"X-API-Key": key}).json()
        assert {"brightness.csv", "qc.json", "manifest.json"} <= {x["path"] for x in labels}
        assert client.get("/readyz").status_code == 200
        print(f"\nS3 down {outage_s:.0f} s: {len(retries)} retries recorded, published once")
    finally:
        fleet.stop_all()
        ctx.close()
        server.stop()
        shutil.rmtree(weed_dir, ignore_errors=True)


def _serve(env: dict, port: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "megovista_core.cli", "serve", "--port", str(port)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)


def test_serve_creates_a_missing_bucket_or_refuses_naming_it(redis_broker, s3_endpoint: str,
                                                             tmp_path: Path) -> None:
    import httpx

    broker, prefix = redis_broker
    bucket = f"megovista-new-{uuid.uuid4().hex[:8]}"
    st = ServiceSettings(database_url=f"sqlite:///{tmp_path / 'api.db'}", store_url=f"s3://{bucket}",
                         s3_endpoint_url=s3_endpoint, s3_access_key="megovista", s3_secret_key="megovista",
                         broker_url=broker, redis_key_prefix=prefix + "serve:", graph=GRAPH_PATH,
                         work_dir=tmp_path / "work")
    upgrade(st.database_url)
    env = {k: v for k, v in os.environ.items() if not k.startswith("MEGOVISTA_")}
    env.update(st.to_env())
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[2])
    refused = bucket + "-x"
    p = subprocess.run([sys.executable, "-m", "megovista_core.cli", "serve", "--port", str(dv.free_port())],
                       env={**env, "MEGOVISTA_STORE_URL": f"s3://{refused}", "MEGOVISTA_CREATE_BUCKET": "false"},
                       capture_output=True, text=True, timeout=60)
    assert p.returncode != 0 and refused in p.stderr and "MEGOVISTA_CREATE_BUCKET=true" in p.stderr, p.stderr
    port = dv.free_port()
    proc = _serve(env, port)
    try:
        def ready() -> dict:
            try:
                r = httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2)
                return {"code": r.status_code, **r.json()}
            except Exception as e:
                if proc.poll() is not None:
                    raise AssertionError(proc.stdout.read()) from e
                return {"code": None}
        body = wait_for(ready, lambda b: b["code"] is not None, 60, 0.3)
        assert body["code"] == 200 and body["checks"]["store"] == "ok", body
        dv.s3_client(s3_endpoint).head_bucket(Bucket=bucket)  # it exists now
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(30)
        out = proc.stdout.read()
        dv.delete_bucket(s3_endpoint, bucket)
    assert "DuplicateTaskNameWarning" not in out
    assert json.loads(next(x for x in out.splitlines() if x.startswith("{")))["store"].startswith(f"s3://{bucket}")
