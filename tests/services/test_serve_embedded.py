"""``megovista serve --embedded`` answers the fleet's upload test over real HTTP, with no servers:
SQLite, the local-folder store and in-process workers in one process started from the CLI."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import httpx

from benchmarks.devservers import free_port
from benchmarks.localfleet import REPO_ROOT
from tests.services.graph_for_tests import GRAPH_PATH
from tests.services.helpers import upload, wait_state


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MEGOVISTA_")}
    env.update({"PYTHONPATH": str(REPO_ROOT), "MEGOVISTA_GRAPH": GRAPH_PATH, "MEGOVISTA_HEARTBEAT_S": "0.2",
                "MEGOVISTA_LEASE_TTL_S": "2", "MEGOVISTA_RECONCILE_INTERVAL_S": "0.5",
                # would point at servers; embedded mode must not use them
                "MEGOVISTA_BROKER_URL": "redis://127.0.0.1:1/0",
                "MEGOVISTA_DATABASE_URL": "postgresql+psycopg://nobody@127.0.0.1:1/none"})
    return env


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "megovista_core.cli", *args]


def test_serve_embedded_upload_reaches_published(tmp_path: Path, recording: Path) -> None:
    data = tmp_path / "data"
    out = subprocess.run(_cli("apikey", "create", "--embedded", "--data", str(data), "--project", "solo",
                              "--scopes", "upload,read", "--json"),
                         env=_env(), cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    key = json.loads(out.stdout)["key"]
    port = free_port()
    log = open(tmp_path / "serve.log", "wb")
    proc = subprocess.Popen(_cli("serve", "--embedded", "--data", str(data), "--port", str(port),
                                 "--log-level", "warning"),
                            env=_env(), cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=log,
                            start_new_session=True)
    try:
        banner = json.loads(proc.stdout.readline())
        assert banner["embedded"] and banner["database"].startswith("sqlite:")
        assert banner["store"].startswith("file://") and banner["publication_rule"] == "qc_verdict"
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(base + "/healthz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline and proc.poll() is None, (tmp_path / "serve.log").read_text()
            time.sleep(0.2)
        with httpx.Client(base_url=base, timeout=30) as client:
            assert client.get("/readyz").json()["ready"]
            eid, r = upload(client, key, recording, parts=3, order=[3, 1, 2], resend=[2])
            assert r.status_code == 202, r.text
            e = wait_state(client, key, eid, ("published", "failed", "qc_failed"), timeout_s=60)
            assert e["state"] == "published", e
            z = zipfile.ZipFile(io.BytesIO(client.get(f"/v1/episodes/{eid}/labels",
                                                      headers={"Authorization": f"Bearer {key}"}).content))
            assert json.loads(z.read("qc.json"))["verdict"] == "pass"
            _, again = upload(client, key, recording, parts=2)
            assert again.status_code == 200 and again.json()["duplicate_of"] == eid
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(30)
        log.close()
    assert (data / "megovista.db").exists() and (data / "store" / "episodes" / eid / "recording.mcap").exists()
