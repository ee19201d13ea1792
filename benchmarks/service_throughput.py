"""Service throughput on this machine: episodes/hour for N worker processes, and the latency
from commit to the first stage starting.

A real fleet — a fresh PostgreSQL database, Redis, SeaweedFS, ``megovista worker`` processes
(concurrency 1 each) and ``megovista beat`` — and the API in this process. First a few
episodes one at a time on an idle fleet (the queue-to-first-stage latency without a backlog),
then a batch uploaded first and committed back to back (throughput: episodes from the first
commit to the last publication; commit validates each recording in the API process, as in
production). Episodes are short simulated recordings with distinct seeds, so none is
deduplicated. Run: ``python -m benchmarks.service_throughput --workers 1 2 --episodes 8``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

PG_ADMIN = "postgresql://postgres@127.0.0.1:5432/postgres"


def make_recordings(n: int, out: Path, seconds: float = 0.5, size: int = 96) -> list[Path]:
    """``n`` short simulated recordings with distinct seeds (cached in ``out``)."""
    from megovista_core.sim.episode import SimConfig, simulate_episode

    paths = []
    for i in range(n):
        folder = out / f"ep{i:03d}-{seconds}s-{size}px"
        rec = folder / "recording.mcap"
        if not rec.exists():
            simulate_episode(SimConfig(seed=1000 + i, seconds=seconds, width=size, height=size, workers=1), folder)
        paths.append(rec)
    return paths


def _pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))]


def service_throughput(workers: int = 1, episodes: int = 8, idle_probes: int = 3, graph: str | None = None,
                       stages: tuple[str, ...] | None = None, recordings_dir: Path | None = None,
                       redis_url: str = "redis://127.0.0.1:6379/14", s3_endpoint: str | None = None) -> dict[str, Any]:
    """Measure the fleet (see the module docstring).

    Args:
        workers: worker processes, each consuming every queue with concurrency 1.
        episodes: episodes in the throughput batch.
        idle_probes: episodes run one at a time first, for the idle latency.
        graph, stages: the plan (default: the core registry's stages).
        recordings_dir: where the simulated recordings are cached.
        redis_url: the broker (a key prefix of this run isolates it).
        s3_endpoint: an S3 server; by default a SeaweedFS is started for the run.

    Returns:
        ``episodes_per_hour``, ``batch_wall_s``, latency statistics (seconds) and the setup.
    """
    import redis
    from fastapi.testclient import TestClient

    from benchmarks import devservers as dv
    from benchmarks.localfleet import LocalFleet
    from services import db as dbmod
    from services.api import create_app
    from services.auth import create_api_key
    from services.broker import CeleryDispatcher
    from services.context import build_context
    from services.settings import ServiceSettings

    tmp = Path(tempfile.mkdtemp(prefix="megovista-bench-"))
    recs = make_recordings(episodes + idle_probes, Path(recordings_dir or tmp / "recordings"))
    weed = None if s3_endpoint else dv.start_seaweedfs()
    endpoint = s3_endpoint or weed.endpoint
    db_name = f"megovista_bench_{uuid.uuid4().hex[:8]}"
    url = dv.create_postgres_database(PG_ADMIN, db_name)
    prefix = f"megovista-bench-{uuid.uuid4().hex[:6]}:"
    bucket = f"megovista-bench-{uuid.uuid4().hex[:8]}"
    fleet = None
    ctx = None
    try:
        dbmod.upgrade(url)
        settings = ServiceSettings(database_url=url, store_url=f"s3://{bucket}", s3_endpoint_url=endpoint,
                                   s3_access_key="bench", s3_secret_key="bench", broker_url=redis_url,
                                   redis_key_prefix=prefix, graph=graph, stages=stages,
                                   allow_ungated_publish=stages is not None, heartbeat_s=2.0,
                                   lease_ttl_s=30.0, reconcile_interval_s=5.0, work_dir=tmp / "api")
        ctx = build_context(settings, CeleryDispatcher.for_settings, create_bucket=True)
        fleet = LocalFleet(settings.with_(work_dir=tmp / "workers"), tmp / "logs")
        fleet.wait_ready(fleet.start_beat(), marker="beat: Starting")
        procs = [fleet.start_worker(f"bench{i}") for i in range(workers)]
        for p in procs:
            fleet.wait_ready(p)
        key, _ = create_api_key(ctx.db, "bench", "upload,read")
        client = TestClient(create_app(ctx))
        h = {"Authorization": f"Bearer {key}"}

        def send(path: Path) -> str:
            data = path.read_bytes()
            eid = client.post("/v1/episodes", json={"name": path.parent.name}, headers=h).json()["id"]
            client.put(f"/v1/episodes/{eid}/parts/1", content=data, headers=h)
            return eid

        def commit(eid: str) -> str:
            r = client.post(f"/v1/episodes/{eid}/commit", json={}, headers=h)
            assert r.status_code == 202, r.text
            return eid

        def submit(path: Path) -> str:
            return commit(send(path))

        def wait(ids: list[str], timeout_s: float = 1800.0) -> list[dict]:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                views = [client.get(f"/v1/episodes/{i}", headers=h).json() for i in ids]
                if all(v["state"] in ("published", "failed", "qc_failed", "canceled") for v in views):
                    return views
                time.sleep(0.2)
            raise TimeoutError(f"episodes not finished after {timeout_s} s")

        idle = []
        for rec in recs[:idle_probes]:
            (v,) = wait([submit(rec)])
            idle.append(v["timings"]["queue_to_first_stage_s"])
        ids = [send(rec) for rec in recs[idle_probes:]]  # uploads first, then commits back to back
        load_before = os.getloadavg()
        t0 = time.perf_counter()
        for eid in ids:
            commit(eid)
        views = wait(ids)
        import datetime as dt

        first_commit = min(dt.datetime.fromisoformat(v["committed_at"].rstrip("Z")) for v in views)
        last_done = max(dt.datetime.fromisoformat(v["finished_at"].rstrip("Z")) for v in views)
        wall = (last_done - first_commit).total_seconds()
        states = [v["state"] for v in views]
        batch_latency = [v["timings"]["queue_to_first_stage_s"] for v in views]
        stage_s: dict[str, list[float]] = {}
        for v in views:
            for s in v["stages"]:
                if s["wall_time_s"] is not None:
                    stage_s.setdefault(s["name"], []).append(s["wall_time_s"])
        return {
            "workers": workers, "episodes": len(ids), "plan": list(ctx.plan.stages),
            "recording": {"seconds": 0.5, "size": "96x96", "bytes": recs[0].stat().st_size},
            "states": {s: states.count(s) for s in set(states)},
            "batch_wall_s": round(wall, 2), "commit_to_done_wall_s": round(time.perf_counter() - t0, 2),
            "load_average_1m": [round(load_before[0], 1), round(os.getloadavg()[0], 1)],
            "episodes_per_hour": round(len(ids) / wall * 3600, 1),
            "idle_queue_to_first_stage_s": {"median": round(statistics.median(idle), 3),
                                            "max": round(max(idle), 3), "n": len(idle)},
            "batch_queue_to_first_stage_s": {"median": round(statistics.median(batch_latency), 3),
                                             "p95": round(_pct(batch_latency, 0.95), 3)},
            "stage_wall_s_median": {k: round(statistics.median(v), 3) for k, v in stage_s.items()},
            "end_to_end_s_median": round(statistics.median(v["timings"]["total_s"] for v in views), 3),
        }
    finally:
        if fleet is not None:
            fleet.stop_all()
        if ctx is not None:
            ctx.close()
        r = redis.Redis.from_url(redis_url)
        for k in r.scan_iter(match=f"{prefix}*", count=500):
            r.delete(k)
        dv.drop_postgres_database(PG_ADMIN, db_name)
        if weed is not None:
            weed.stop()
        shutil.rmtree(tmp, ignore_errors=True)  # the recordings stay when cached elsewhere


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--idle-probes", type=int, default=3)
    p.add_argument("--graph", default=None, help="module:ATTR of another stage graph")
    p.add_argument("--stages", default=None, help="comma-separated plan")
    p.add_argument("--recordings", default=str(Path(tempfile.gettempdir()) / "megovista-bench-recordings"))
    a = p.parse_args(argv)
    rows = []
    for w in a.workers:
        r = service_throughput(w, a.episodes, a.idle_probes, a.graph,
                               tuple(a.stages.split(",")) if a.stages else None, Path(a.recordings))
        rows.append(r)
        print(json.dumps(r), flush=True)
    print(f"\n{'workers':>7} {'episodes':>8} {'wall s':>8} {'episodes/h':>11} {'idle q->1st s':>14} "
          f"{'batch q->1st p50':>17}  plan")
    for r in rows:
        print(f"{r['workers']:>7} {r['episodes']:>8} {r['batch_wall_s']:>8} {r['episodes_per_hour']:>11} "
              f"{r['idle_queue_to_first_stage_s']['median']:>14} {r['batch_queue_to_first_stage_s']['median']:>17}"
              f"  {','.join(r['plan'])}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
