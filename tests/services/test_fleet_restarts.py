"""Restarts of the servers under a real fleet (``megovista worker`` processes, no beat): the
broker (a private ``redis-server`` without persistence, killed and started again on its port:
every queued and unacknowledged message is gone) and PostgreSQL (a private cluster stopped with
``pg_ctl -m immediate`` — every connection cut — and started again some seconds later), each
while an episode's stage runs.

Each restart ends with: the episode published once and only after a QC pass, an event
recording what happened, no labels lost, and no 500 from the API while the server is away.
Long variants: ``MEGOVISTA_FAULT_REDIS_OUTAGE_S``, ``MEGOVISTA_FAULT_PG_OUTAGE_S``.
"""

from __future__ import annotations

import os
import signal
import time
import uuid
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from benchmarks import devservers as dv
from benchmarks.localfleet import LocalFleet
from services.api import create_app
from services.auth import create_api_key
from services.broker import CeleryDispatcher
from services.context import build_context
from services.db import upgrade
from tests.services.conftest import _missing
from tests.services.test_fleet_faults import DONE, _events, _settings
from tests.services.helpers import episode, upload, wait_for, wait_state

pytestmark = [pytest.mark.slow, pytest.mark.servers]


def _holding(client, key: str, eid: str) -> None:
    wait_for(lambda: episode(client, key, eid),
             lambda e: any(s["name"] == "brightness" and s["message"] == "holding" for s in e["stages"]), 60)


def _published_once(client, key: str, eid: str, ctx) -> dict:
    e = wait_state(client, key, eid, DONE, timeout_s=90)
    assert e["state"] == "published" and e["publish_count"] == 1 and e["qc"]["verdict"] == "pass", e
    assert len(_events(ctx, eid, "state:published")) == 1
    labels = client.get(f"/v1/episodes/{eid}/label-files", headers={"X-API-Key": key}).json()
    assert {"brightness.csv", "imu.json", "qc.json", "manifest.json"} <= {x["path"] for x in labels}, labels
    for path in ("brightness.csv", "qc.json"):
        assert client.get(f"/v1/episodes/{eid}/labels/{path}", headers={"X-API-Key": key}).status_code == 200
    return e


def _private_redis() -> dv.RedisServer:
    try:
        return dv.start_redis()
    except (FileNotFoundError, RuntimeError) as e:
        _missing(f"a private redis-server ({e})")


def _private_postgres() -> dv.PostgresServer:
    try:
        return dv.start_postgres()
    except (FileNotFoundError, RuntimeError, OSError, KeyError) as e:
        _missing(f"a private PostgreSQL cluster ({e})")


def test_broker_restart_losing_every_message_is_healed_and_the_episode_publishes_once(
        pg_databases, s3_endpoint: str, tmp_path: Path, recording: Path) -> None:
    outage_s = float(os.environ.get("MEGOVISTA_FAULT_REDIS_OUTAGE_S", "4"))
    redis_server = _private_redis()
    pg = pg_databases()
    upgrade(pg)
    bucket = f"megovista-redis-{uuid.uuid4().hex[:8]}"
    # fast leases and passes; resend_after_s stays at its default (30 min): a broker that lost
    # its messages must be noticed, not waited out
    st = _settings(pg, redis_server.url, "megovista:", s3_endpoint, bucket, tmp_path, heartbeat_s=0.5,
                   lease_ttl_s=5.0, reconcile_interval_s=1.0, retry_backoff_s=1.0)
    assert st.resend_after_s >= 1800
    ctx = build_context(st, CeleryDispatcher.for_settings, create_bucket=True)
    fleet = LocalFleet(st.with_(work_dir=tmp_path / "workers"), tmp_path / "logs")
    client = TestClient(create_app(ctx), raise_server_exceptions=False)
    key, _ = create_api_key(ctx.db, "redis", "upload,read")
    try:
        # one worker, one slot: while brightness holds, imu waits in the queue
        w = fleet.start_worker(f"w-{uuid.uuid4().hex[:4]}")
        fleet.wait_ready(w)
        eid, r = upload(client, key, recording, parts=1, params={"brightness": {"hold_s": 3.0}})
        assert r.status_code == 202, r.text
        _holding(client, key, eid)
        redis_server.stop()  # a crash: queued and unacked messages are gone with it
        t_down = time.monotonic()
        r = client.get(f"/v1/episodes/{eid}", headers={"X-API-Key": key})
        assert r.status_code == 200, r.text  # the database answers without the broker
        r = client.get("/readyz")
        assert r.status_code == 503 and r.json()["checks"]["broker"].startswith("error"), r.text
        time.sleep(max(0.0, outage_s - (time.monotonic() - t_down)))
        redis_server.start()
        t_up = time.monotonic()
        e = _published_once(client, key, eid, ctx)
        healed_s = time.monotonic() - t_up
        lost = _events(ctx, eid, "broker:resent")
        assert len(lost) == 1 and "lost its messages" in lost[0].detail["reason"], [x.detail for x in lost]
        assert "imu" in lost[0].detail["resent"], lost[0].detail  # queued behind brightness: lost
        assert w.alive(), w.log()[-3000:]
        assert client.get("/readyz").status_code == 200
        print(f"\nbroker down {outage_s:.0f} s, every message lost: published {healed_s:.1f} s after "
              f"its restart; resent {lost[0].detail['resent']}; stages "
              f"{ {s['name']: s['attempt'] for s in e['stages']} }")
    finally:
        fleet.stop_all()
        ctx.close()
        redis_server.close()
        dv.delete_bucket(s3_endpoint, bucket)


@pytest.mark.parametrize("stage_ends", ["after", "during"])
def test_postgres_restart_mid_stage_is_ridden_out_and_the_episode_publishes_once(
        stage_ends: str, redis_broker, s3_endpoint: str, tmp_path: Path, recording: Path) -> None:
    """``after``: the stage holds past the outage (its heartbeats fail, then work again: the
    lease is kept and a ``database:unreachable`` event records the gap). ``during``: the stage
    finishes while the database is away, so it cannot record its success: the task is retried,
    the lease runs out and the reconciler re-sends the run (a ``lease:expired`` event), which
    runs again (or reuses the artifacts, when they were stored before the outage hit)."""
    outage_s = float(os.environ.get("MEGOVISTA_FAULT_PG_OUTAGE_S", "6"))
    pg_server = _private_postgres()
    pg = dv.create_postgres_database(pg_server.admin_url, "megovista")
    upgrade(pg)
    broker, prefix = redis_broker
    bucket = f"megovista-pg-{uuid.uuid4().hex[:8]}"
    # the lease (10 s) outlives the outage, so the running stage keeps it and goes on
    st = _settings(pg, broker, prefix + "pgdown:", s3_endpoint, bucket, tmp_path, heartbeat_s=0.5,
                   lease_ttl_s=10.0, reconcile_interval_s=1.0, retry_backoff_s=1.0)
    ctx = build_context(st, CeleryDispatcher.for_settings, create_bucket=True)
    fleet = LocalFleet(st.with_(work_dir=tmp_path / "workers"), tmp_path / "logs")
    client = TestClient(create_app(ctx), raise_server_exceptions=False)
    key, _ = create_api_key(ctx.db, "pgdown", "upload,read")
    try:
        workers = [fleet.start_worker(f"w{i}-{uuid.uuid4().hex[:4]}") for i in range(2)]
        for w in workers:
            fleet.wait_ready(w)
        hold_s = outage_s + 4 if stage_ends == "after" else 1.5
        eid, r = upload(client, key, recording, parts=1, params={"brightness": {"hold_s": hold_s}})
        assert r.status_code == 202, r.text
        _holding(client, key, eid)
        pg_server.stop("immediate")  # every connection cut at once
        t_down = time.monotonic()
        r = client.get(f"/v1/episodes/{eid}", headers={"X-API-Key": key})
        assert r.status_code == 503 and "database" in r.json()["detail"]["message"], r.text
        assert r.headers.get("Retry-After")
        r = client.get("/readyz")
        assert r.status_code == 503 and r.json()["checks"]["database"].startswith("error"), r.text
        time.sleep(max(0.0, outage_s - (time.monotonic() - t_down)))
        pg_server.start()
        t_up = time.monotonic()
        e = _published_once(client, key, eid, ctx)
        healed_s = time.monotonic() - t_up
        if stage_ends == "after":
            outages = _events(ctx, eid, "database:unreachable")
            assert len(outages) == 1 and outages[0].stage == "brightness", [x.kind for x in outages]
            assert outages[0].detail["lease_kept"], outages[0].detail
            assert outages[0].detail["seconds"] >= 0.5 * outage_s, outages[0].detail
            seen = outages[0].detail
        else:
            lost = _events(ctx, eid, "lease:expired")
            assert len(lost) == 1 and lost[0].stage == "brightness", [x.detail for x in lost]
            assert {s["name"]: s["attempt"] for s in e["stages"]}["brightness"] == 2
            seen = lost[0].detail
        for w in workers:
            assert w.alive(), w.log()[-3000:]
        assert client.get("/readyz").status_code == 200
        print(f"\nPostgreSQL down {outage_s:.0f} s, stage ends {stage_ends} it: published {healed_s:.1f} s "
              f"after its restart; recorded {seen}; stages { {s['name']: s['attempt'] for s in e['stages']} }")
    finally:
        fleet.stop_all()
        ctx.close()
        pg_server.close()
        dv.delete_bucket(s3_endpoint, bucket)


def test_the_broker_marker_tells_a_lost_broker_from_a_new_one() -> None:
    """``CeleryDispatcher.broker_lost`` on a private redis-server: a first look is not certain,
    a flushed or restarted-empty broker is, and so is one that was unreachable; a second
    process that finds the marker re-created by the first says nothing (one event per loss)."""
    from megovista_core.plan import load_graph, make_plan
    from services.settings import ServiceSettings
    from tests.services.graph_for_tests import GRAPH_PATH

    server = _private_redis()
    try:
        st = ServiceSettings(broker_url=server.url, redis_key_prefix="m:", graph=GRAPH_PATH)
        plan = make_plan(load_graph(GRAPH_PATH), None)
        a, b = CeleryDispatcher.for_settings(st, plan), CeleryDispatcher.for_settings(st, plan)
        first = a.broker_lost()
        assert first is not None and first[1] is False, first
        assert b.broker_lost() is None and a.broker_lost() is None
        server.stop()
        server.start()  # no persistence: the marker is gone with the queues
        reason, certain = a.broker_lost()
        assert certain and "lost its messages" in reason
        assert b.broker_lost() is None  # a re-created it: b's pass stays quiet
        server.stop()
        with pytest.raises(Exception):
            b.broker_lost()
        server.start()
        reason, certain = b.broker_lost()  # b could not reach it: sends may have been refused
        assert certain and "lost its messages" in reason  # (emptied too: that is said first)
        assert a.broker_lost() is None
        import redis

        redis.Redis.from_url(server.url).flushall()
        assert a.broker_lost()[1] and b.broker_lost() is None
    finally:
        server.close()
    # a broker with persistence keeps the marker (and its queues) across a restart: only a
    # process that could not reach it meanwhile (its sends may have been refused) says so
    kept = dv.RedisServer(dv.free_port(), server.data_dir, persist=True)
    kept.data_dir.mkdir(parents=True, exist_ok=True)
    kept.start()
    try:
        st = ServiceSettings(broker_url=kept.url, redis_key_prefix="m:", graph=GRAPH_PATH)
        a, b = CeleryDispatcher.for_settings(st, plan), CeleryDispatcher.for_settings(st, plan)
        a.broker_lost(), b.broker_lost()
        kept.stop(signal.SIGTERM)
        with pytest.raises(Exception):
            a.broker_lost()
        kept.start()
        reason, certain = a.broker_lost()
        assert certain and "unreachable" in reason, reason
        assert b.broker_lost() is None and a.broker_lost() is None
    finally:
        kept.close()
