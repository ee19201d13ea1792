"""Load on this machine (issue 16, item 4): N concurrent uploads of short simulated episodes to a
real ``megovista serve`` (its own process, over loopback HTTP), 2 ``megovista worker`` processes
busy on them, and C concurrent clients polling the API the whole time; throughput, API latency
p50/p99 while the workers run, and every episode in a final state.

Real servers: a fresh PostgreSQL database, Redis (a key prefix of this run), a SeaweedFS started
for the run. Bounded: every loop stops by itself (all episodes final, or ``--timeout-s``).
The stage graph is the tests' cheap graph (``--graph``; the core's stages take minutes per
episode on two cores); episodes differ by a QC parameter, so none is deduplicated.

Run: ``python -m benchmarks.service_load --episodes 20 --clients 20 --workers 2``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

PG_ADMIN = "postgresql://postgres@127.0.0.1:5432/postgres"
FINAL = ("published", "failed", "qc_failed", "canceled")


def _pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))] if s else float("nan")


def service_load(episodes: int = 20, clients: int = 20, workers: int = 2, parts: int = 2,
                 graph: str = "tests.services.graph_for_tests:GRAPH", timeout_s: float = 600.0,
                 redis_url: str = "redis://127.0.0.1:6379/13", api_processes: int = 1) -> dict[str, Any]:
    import httpx
    import redis

    from benchmarks import devservers as dv
    from benchmarks.localfleet import REPO_ROOT, LocalFleet
    from megovista_core.sim.episode import SimConfig, simulate_episode
    from services import db as dbmod
    from services.auth import create_api_key
    from services.settings import ServiceSettings

    tmp = Path(tempfile.mkdtemp(prefix="megovista-load-"))
    simulate_episode(SimConfig(seed=7, seconds=1.0, width=160, height=160, workers=1), tmp / "rec")
    data = (tmp / "rec" / "recording.mcap").read_bytes()
    weed = dv.start_seaweedfs()
    db_name = f"megovista_load_{uuid.uuid4().hex[:8]}"
    url = dv.create_postgres_database(PG_ADMIN, db_name)
    prefix = f"megovista-load-{uuid.uuid4().hex[:6]}:"
    fleet, api = None, None
    try:
        dbmod.upgrade(url)
        port = dv.free_port()
        settings = ServiceSettings(database_url=url, store_url=f"s3://megovista-load-{uuid.uuid4().hex[:6]}",
                                   s3_endpoint_url=weed.endpoint, s3_access_key="load", s3_secret_key="load",
                                   broker_url=redis_url, redis_key_prefix=prefix, graph=graph,
                                   work_dir=tmp / "work", rate_limit_per_s=0.0,
                                   project_max_uploading=10 * episodes)
        database = dbmod.Database(url)
        key, _ = create_api_key(database, "load", "upload,read")
        database.dispose()
        fleet = LocalFleet(settings.with_(work_dir=tmp / "workers"), tmp / "logs")
        procs = [fleet.start_worker(f"load{i}") for i in range(workers)]
        env = fleet.env()
        log = open(tmp / "api.log", "wb")
        api = subprocess.Popen([sys.executable, "-m", "megovista_core.cli", "serve", "--port", str(port),
                                "--log-level", "warning", "--processes", str(api_processes)], cwd=str(REPO_ROOT), env=env, stdout=log,
                               stderr=subprocess.STDOUT, start_new_session=True)
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(base + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or api.poll() is not None:
                raise RuntimeError((tmp / "api.log").read_text()[-3000:])
            time.sleep(0.3)
        for p in procs:
            fleet.wait_ready(p)
        h = {"Authorization": f"Bearer {key}"}
        lat: dict[str, list[float]] = {}
        srv: dict[str, list[float]] = {}
        errors: list[str] = []
        lock = threading.Lock()
        ids: list[str] = []
        stop = threading.Event()
        uploaded = threading.Event()
        end_at = time.monotonic() + timeout_s

        def timed(c: httpx.Client, what: str, method: str, path: str, **kw) -> httpx.Response:
            t0 = time.perf_counter()
            r = c.request(method, base + path, headers=h, timeout=60, **kw)
            dt_ = time.perf_counter() - t0
            timing = r.headers.get("server-timing", "")
            server = float(timing.split("dur=")[1]) / 1000 if "dur=" in timing else None
            with lock:
                lat.setdefault(what, []).append(dt_)
                if what in ("get", "list"):  # reads, by phase: while uploads commit, or after
                    phase = "reads_during_uploads" if not uploaded.is_set() else "reads_while_workers_run"
                    lat.setdefault(phase, []).append(dt_)
                    if server is not None:  # the API's own time (Server-Timing), without the
                        srv.setdefault(phase, []).append(server)  # clients' queueing
                if r.status_code >= 500:
                    errors.append(f"{method} {path} {r.status_code}")
            return r

        step = -(-len(data) // parts)
        chunks = [data[i:i + step] for i in range(0, len(data), step)]

        def uploader(i: int) -> None:
            with httpx.Client() as c:
                body = {"name": f"load-{i}", "sha256": hashlib.sha256(data).hexdigest(), "size_bytes": len(data),
                        "params": {"qc": {"gates": {"max_gravity_error": 1.0 + i / 1000}}}}
                eid = timed(c, "init", "POST", "/v1/episodes", json=body).json()["id"]
                for n in reversed(range(1, len(chunks) + 1)):
                    timed(c, "part", "PUT", f"/v1/episodes/{eid}/parts/{n}", content=chunks[n - 1])
                r = timed(c, "commit", "POST", f"/v1/episodes/{eid}/commit", json={})
                assert r.status_code == 202, r.text
                with lock:
                    ids.append(eid)

        def poller(j: int) -> None:
            with httpx.Client() as c:
                k = 0
                while not stop.is_set() and time.monotonic() < end_at:
                    with lock:
                        mine = list(ids)
                    if mine:
                        timed(c, "get", "GET", f"/v1/episodes/{mine[(j + k) % len(mine)]}")
                    if k % 5 == 0:
                        timed(c, "list", "GET", "/v1/episodes?limit=50")
                    k += 1
                    time.sleep(0.05)

        t_start = time.perf_counter()
        pollers = [threading.Thread(target=poller, args=(j,), daemon=True) for j in range(clients)]
        for t in pollers:
            t.start()
        ups = [threading.Thread(target=uploader, args=(i,), daemon=True) for i in range(episodes)]
        for t in ups:
            t.start()
        for t in ups:
            t.join(timeout=max(1.0, end_at - time.monotonic()))
        t_uploaded = time.perf_counter()
        uploaded.set()
        states: dict[str, str] = {}
        with httpx.Client() as c:
            while time.monotonic() < end_at:
                views = [c.get(f"{base}/v1/episodes/{i}", headers=h, timeout=30).json() for i in ids]
                states = {v["id"]: v["state"] for v in views}
                if len(ids) == episodes and all(s in FINAL for s in states.values()):
                    break
                time.sleep(0.5)
        t_done = time.perf_counter()
        stop.set()
        for t in pollers:
            t.join(timeout=10)
        all_lat = [x for v in lat.values() for x in v]
        reads = lat.get("get", []) + lat.get("list", [])
        counts = {s: list(states.values()).count(s) for s in set(states.values())}
        return {
            "episodes": episodes, "committed": len(ids), "clients": clients, "workers": workers,
            "api_processes": api_processes,
            "plan_graph": graph, "recording_bytes": len(data), "parts": len(chunks),
            "final_states": counts, "all_final": len(ids) == episodes and all(s in FINAL for s in states.values()),
            "upload_wall_s": round(t_uploaded - t_start, 2), "total_wall_s": round(t_done - t_start, 2),
            "episodes_per_min": round(60 * len(ids) / (t_done - t_start), 1),
            "requests": len(all_lat), "server_errors_5xx": len(errors),
            "api_latency_ms": {k: {"n": len(v), "p50": round(1000 * _pct(v, 0.5), 1),
                                   "p99": round(1000 * _pct(v, 0.99), 1), "max": round(1000 * max(v), 1)}
                               for k, v in sorted(lat.items())},
            "read_latency_ms_p50_p99": [round(1000 * _pct(reads, 0.5), 1), round(1000 * _pct(reads, 0.99), 1)],
            "server_side_read_ms": {k: {"n": len(v), "p50": round(1000 * _pct(v, 0.5), 1),
                                        "p99": round(1000 * _pct(v, 0.99), 1)} for k, v in sorted(srv.items())},
            "load_average_1m": round(os.getloadavg()[0], 2), "cpus": os.cpu_count(),
        }
    finally:
        if api is not None and api.poll() is None:
            import signal

            os.killpg(api.pid, signal.SIGTERM)
            try:
                api.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(api.pid, signal.SIGKILL)
        if fleet is not None:
            fleet.stop_all()
        r = redis.Redis.from_url(redis_url)
        for k in r.scan_iter(match=f"{prefix}*", count=500):
            r.delete(k)
        dv.drop_postgres_database(PG_ADMIN, db_name)
        weed.stop()
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--clients", type=int, default=20)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--parts", type=int, default=2)
    p.add_argument("--graph", default="tests.services.graph_for_tests:GRAPH")
    p.add_argument("--timeout-s", type=float, default=600.0)
    p.add_argument("--api-processes", type=int, default=1, help="megovista serve --processes")
    a = p.parse_args(argv)
    r = service_load(a.episodes, a.clients, a.workers, a.parts, a.graph, a.timeout_s,
                     api_processes=a.api_processes)
    print(json.dumps(r, indent=1))
    return 0 if r["all_final"] and r["server_errors_5xx"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
