"""The upload/download client (``services.client``, ``megovista upload|download``) and the API's
exports, against the embedded service: in-process (FastAPI's TestClient) for the logic, and a
real ``megovista serve --embedded`` over HTTP for a client process killed mid-upload."""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path
from typing import Iterator

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from benchmarks.devservers import free_port
from benchmarks.localfleet import REPO_ROOT
from megovista_core.errors import InputError
from megovista_core.labels.exports import load_labels
from services.api import create_app
from services.auth import create_api_key
from services.client import (ApiError, ServiceClient, digest_file, download_export, download_labels,
                             idempotency_key, upload_recording, wait_for_episode)
from services.embedded import start_embedded
from tests.services.conftest import embedded_settings
from tests.services.graph_client import GRAPH_PATH, LABEL_FILES

PART = 128 * 1024


class Svc:
    """The embedded service in-process, on the client tests' graph."""

    def __init__(self, data_dir: Path) -> None:
        self.ctx, self.rec = start_embedded(embedded_settings(data_dir, graph=GRAPH_PATH))
        self.http = TestClient(create_app(self.ctx))
        self.key, _ = create_api_key(self.ctx.db, "proj-a", "upload,read")
        self.reader, _ = create_api_key(self.ctx.db, "proj-a", "read")
        self.other, _ = create_api_key(self.ctx.db, "proj-b", "upload,read")

    def client(self, key: str | None = None) -> ServiceClient:
        return ServiceClient(key=key or self.key, http=self.http, backoff_s=0.05)

    def close(self) -> None:
        self.rec.stop()
        self.ctx.close()


@pytest.fixture
def svc(work_dir: Path) -> Iterator[Svc]:
    s = Svc(work_dir)
    yield s
    s.close()


@pytest.fixture(scope="session")
def detections(tiny_episode: Path) -> Path:
    return tiny_episode / "detections.jsonl"


def test_digest_file_hashes_the_file_and_its_parts(recording: Path) -> None:
    data = recording.read_bytes()
    d = digest_file(recording, PART)
    assert d.sha256 == hashlib.sha256(data).hexdigest() and d.size == len(data)
    assert d.parts == -(-len(data) // PART)
    assert all(d.part_sha256[n - 1] == hashlib.sha256(data[(n - 1) * PART:n * PART]).hexdigest()
               for n in range(1, d.parts + 1))
    assert d.read_part(d.parts) == data[(d.parts - 1) * PART:]
    k = idempotency_key(d.sha256, {"qc": {"gates": {"min_frames": 3}}}, {"detections": "ab"})
    assert k == idempotency_key(d.sha256, {"qc": {"gates": {"min_frames": 3}}}, {"detections": "ab"})
    assert k != idempotency_key(d.sha256, None, {"detections": "ab"}) and d.sha256 in k


def test_upload_with_detections_wait_and_download(svc: Svc, recording: Path, detections: Path,
                                                  tmp_path: Path) -> None:
    with svc.client() as c:
        res = upload_recording(c, recording, inputs={"detections": detections}, part_size=PART,
                               params={"qc": {"gates": {"min_frames": 3}}})
        assert res.committed and not res.resumed and not res.deduplicated
        assert res.parts_sent == list(range(1, res.parts + 1)) and res.parts_skipped == []
        assert res.inputs_sent == ["detections"]
        seen: list[str] = []
        ep = wait_for_episode(c, res.episode_id, interval_s=0.1, timeout_s=60,
                              on_update=lambda e: seen.append(e["state"]))
        assert ep["state"] == "published", ep
        assert ep["inputs"]["detections"]["sha256"] == hashlib.sha256(detections.read_bytes()).hexdigest()
        assert ep["params"] == {"qc": {"gates": {"min_frames": 3}}}
        assert ep["metadata"]["part_size_bytes"] == PART and ep["name"] == "recording"
        files = download_labels(c, res.episode_id, tmp_path / "labels")
        assert set(LABEL_FILES) | {"qc.json", "manifest.json"} <= set(files)
        assert not list((tmp_path / "labels").glob(".*.zip"))
        ls = load_labels(tmp_path / "labels")
        assert len(ls) == 30 and ls.qc["verdict"] == "pass"
        # the same work again: the idempotency key finds the committed episode, nothing is sent
        again = upload_recording(c, recording, inputs={"detections": detections}, part_size=PART,
                                 params={"qc": {"gates": {"min_frames": 3}}})
        assert again.episode_id == res.episode_id and again.resumed and not again.committed
        assert again.parts_sent == [] and again.episode["state"] == "published"
    with svc.client(svc.other) as c, pytest.raises(ApiError) as e:
        download_labels(c, res.episode_id, tmp_path / "x")  # another project's: 404
    assert e.value.status == 404


def test_resume_sends_only_the_missing_parts(svc: Svc, recording: Path) -> None:
    with svc.client() as c:
        first = upload_recording(c, recording, part_size=PART, stop_after_parts=3)
        assert first.parts_sent == [1, 2, 3] and not first.committed
        # a resumed upload keeps the part size it started with, whatever is asked now
        res = upload_recording(c, recording, part_size=PART * 2)
        assert res.episode_id == first.episode_id and res.resumed and res.part_size == PART
        assert res.parts_skipped == [1, 2, 3] and res.parts_sent == list(range(4, res.parts + 1))
        assert res.committed and res.episode["state"] in ("queued", "running", "published")
        assert wait_for_episode(c, res.episode_id, interval_s=0.1, timeout_s=60)["state"] == "published"


def test_a_part_that_differs_on_the_server_is_sent_again(svc: Svc, recording: Path) -> None:
    with svc.client() as c:
        first = upload_recording(c, recording, part_size=PART, stop_after_parts=2)
        eid = first.episode_id
        c.request("PUT", f"/v1/episodes/{eid}/parts/2", "damage", content=b"not the part")
        res = upload_recording(c, recording, part_size=PART)
        assert res.parts_skipped == [1] and res.parts_sent[0] == 2 and res.committed


def test_refused_detections_are_an_input_error_and_the_upload_stays_open(
        svc: Svc, recording: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"timestamp_ns": 1, "hands": []}\nnot json\n')
    with svc.client() as c:
        with pytest.raises(InputError) as e:
            upload_recording(c, recording, inputs={"detections": bad}, part_size=PART)
        assert e.value.field
        eid = c.create_episode({"idempotency_key": idempotency_key(
            digest_file(recording, PART).sha256, None,
            {"detections": hashlib.sha256(bad.read_bytes()).hexdigest()})})[0]["id"]
        assert c.episode(eid)["state"] == "uploading"


def test_api_exports_of_a_published_episode(svc: Svc, recording: Path, tmp_path: Path) -> None:
    import h5py
    import pyarrow.parquet as pq
    from mcap.reader import make_reader

    with svc.client() as c:
        opened = upload_recording(c, recording, part_size=PART, stop_after_parts=1)
        with pytest.raises(ApiError) as e:  # not published (still uploading): 409 with the state
            download_export(c, opened.episode_id, "egodex-hdf5", tmp_path / "early.hdf5")
        assert e.value.status == 409 and "uploading" in str(e.value)
        res = upload_recording(c, recording, part_size=1 << 20, name="other", key="export-test")
        eid = res.episode_id
        assert wait_for_episode(c, eid, interval_s=0.1, timeout_s=60)["state"] == "published"
        labels = load_labels(download_labels_to(c, eid, tmp_path / "labels"))
        # lerobot: a zip of the dataset folder, unpacked by the client
        files = download_export(c, eid, "lerobot", tmp_path / "ds")
        assert "meta/info.json" in files
        t = pq.read_table(tmp_path / "ds" / "data" / "chunk-000" / "episode_000000.parquet")
        assert t.num_rows == len(labels)
        assert np.array_equal(np.asarray(t.column("timestamp_ns").to_pylist()), labels.timestamps_ns)
        # egodex with the recording's intrinsics
        r = svc.http.get(f"/v1/episodes/{eid}/exports/egodex-hdf5?with_recording=true",
                         headers={"Authorization": f"Bearer {svc.reader}"})
        assert r.status_code == 200, r.text
        (tmp_path / "e.hdf5").write_bytes(r.content)
        with h5py.File(tmp_path / "e.hdf5", "r") as f:
            assert f["transforms/camera"].shape == (len(labels), 4, 4)
            assert f["camera/intrinsic"].shape == (3, 3)
            p = labels.hands["left"].present
            assert np.abs(f["transforms/leftIndexFingerTip"][()][p, :3, 3]
                          - labels.hands["left"].joints_world[p, 8]).max() < 1e-9
        # foxglove with every other MID image
        download_export(c, eid, "foxglove-mcap", tmp_path / "r.mcap")
        r = svc.http.get(f"/v1/episodes/{eid}/exports/foxglove-mcap?with_recording=true&image_every=2",
                         headers={"Authorization": f"Bearer {svc.key}"})
        (tmp_path / "ri.mcap").write_bytes(r.content)
        for name, images in (("r.mcap", 0), ("ri.mcap", 15)):
            with open(tmp_path / name, "rb") as f:
                summary = make_reader(f).get_summary()
            by_topic = {summary.channels[ch].topic: n
                        for ch, n in summary.statistics.channel_message_counts.items()}
            assert by_topic["/tf"] == len(labels) and by_topic.get("/cam/mid", 0) == images
        # rerun
        download_export(c, eid, "rerun", tmp_path / "l.rrd")
        from rerun.chunk import RrdReader

        assert any(ch.entity_path == "/world/head" for ch in RrdReader(tmp_path / "l.rrd").stream())
        # unknown format, another project's episode
        r = svc.http.get(f"/v1/episodes/{eid}/exports/csv", headers={"Authorization": f"Bearer {svc.key}"})
        assert r.status_code == 404 and "lerobot" in r.text
        r = svc.http.get(f"/v1/episodes/{eid}/exports/rerun", headers={"Authorization": f"Bearer {svc.other}"})
        assert r.status_code == 404
    assert not list((Path(svc.ctx.settings.work_dir) / "exports").iterdir())  # scratch cleaned


def download_labels_to(c: ServiceClient, eid: str, out: Path) -> Path:
    download_labels(c, eid, out)
    return out


# ----------------------------------------------------------- over HTTP, with processes killed
def _env(extra: dict[str, str] | None = None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MEGOVISTA_")}
    env.update({"PYTHONPATH": str(REPO_ROOT), "MEGOVISTA_GRAPH": GRAPH_PATH, "MEGOVISTA_HEARTBEAT_S": "0.2",
                "MEGOVISTA_LEASE_TTL_S": "2", "MEGOVISTA_RECONCILE_INTERVAL_S": "0.5",
                "MEGOVISTA_BROKER_URL": "redis://127.0.0.1:1/0",
                "MEGOVISTA_DATABASE_URL": "postgresql+psycopg://nobody@127.0.0.1:1/none"})
    env.update(extra or {})
    return env


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "megovista_core.cli", *args]


def _put_parts(log: Path, eid: str) -> list[int]:
    """Part numbers of the ``PUT .../parts/N`` requests the server answered 200 (access log)."""
    pat = re.compile(rf'"PUT /v1/episodes/{eid}/parts/(\d+) HTTP/1\.1" 200')
    return [int(m.group(1)) for m in pat.finditer(log.read_text(errors="replace"))]


@pytest.mark.slow
def test_a_killed_upload_resumes_over_http(tmp_path: Path, recording: Path, detections: Path) -> None:
    data = tmp_path / "data"
    out = subprocess.run(_cli("apikey", "create", "--embedded", "--data", str(data), "--project", "solo",
                              "--scopes", "upload,read", "--json"),
                         env=_env(), cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    key = json.loads(out.stdout)["key"]
    port = free_port()
    server_log = tmp_path / "serve.log"
    with open(server_log, "wb") as log:
        server = subprocess.Popen(_cli("serve", "--embedded", "--data", str(data), "--port", str(port),
                                       "--log-level", "info"),
                                  env=_env(), cwd=REPO_ROOT, stdout=log, stderr=subprocess.STDOUT,
                                  start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    client_env = _env({"MEGOVISTA_API_KEY": key, "MEGOVISTA_SERVER": base})
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(base + "/healthz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline and server.poll() is None, server_log.read_text()
            time.sleep(0.2)
        size = recording.stat().st_size
        n_parts = -(-size // PART)
        upload = _cli("upload", str(recording), "--detections", str(detections), "--part-size", str(PART),
                      "--max-rate", str(PART * 2))  # about half a second per part
        first_log = tmp_path / "client1.log"
        with open(first_log, "wb") as clog:
            client = subprocess.Popen(upload, env=client_env, cwd=REPO_ROOT, stdout=clog,
                                      stderr=subprocess.STDOUT)
        # kill it (SIGKILL: no clean-up of any kind) once three parts have arrived
        with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {key}"}, timeout=10) as h:
            eid, received = None, []
            deadline = time.monotonic() + 60
            while len(received) < 3:
                assert client.poll() is None, first_log.read_text()
                assert time.monotonic() < deadline, first_log.read_text()
                items = h.get("/v1/episodes").json()["items"]
                if items:
                    eid = items[0]["id"]
                    received = [p["n"] for p in h.get(f"/v1/episodes/{eid}/parts").json()]
                time.sleep(0.05)
            client.send_signal(signal.SIGKILL)
            client.wait(10)
            received = sorted(p["n"] for p in h.get(f"/v1/episodes/{eid}/parts").json())
            assert h.get(f"/v1/episodes/{eid}").json()["state"] == "uploading"
        assert 3 <= len(received) < n_parts, received
        put_before = _put_parts(server_log, eid)
        assert sorted(put_before) == received  # a part cut off mid-body is not stored
        # run it again: only the missing parts go, then detections, commit, and the stages
        second = subprocess.run([*upload[:-2], "--wait", "--poll", "0.2", "--timeout", "120",
                                 "--out", str(tmp_path / "labels"), "--json"],
                                env=client_env, cwd=REPO_ROOT, capture_output=True, text=True,
                                timeout=300)
        assert second.returncode == 0, second.stdout + second.stderr
        summary = json.loads(second.stdout)
        missing = [n for n in range(1, n_parts + 1) if n not in received]
        assert summary["episode_id"] == eid and summary["resumed"] is True
        assert summary["parts_skipped"] == received and summary["parts_sent"] == missing
        assert summary["inputs_sent"] == ["detections"] and summary["committed"] is True
        assert summary["state"] == "published" and summary["qc"]["verdict"] == "pass"
        put_after = _put_parts(server_log, eid)[len(put_before):]
        assert sorted(put_after) == missing  # the server saw exactly the missing parts
        assert "stages" in second.stderr and "upload" in second.stderr  # the progress bars
        assert set(LABEL_FILES) <= set(summary["downloaded"])
        assert (tmp_path / "labels" / "qc.json").is_file()
        # download by episode id, the key from the environment
        dl = subprocess.run(_cli("download", eid, str(tmp_path / "again"), "--server", base),
                            env=client_env, cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
        assert dl.returncode == 0, dl.stderr
        assert (tmp_path / "again" / "hands_mano.npz").read_bytes() == \
            (tmp_path / "labels" / "hands_mano.npz").read_bytes()
        # an unknown episode: exit 1 with the server's answer; no key at all: exit 2
        bad = subprocess.run(_cli("download", "nope", str(tmp_path / "x")), env=client_env,
                             cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
        assert bad.returncode == 1 and "404" in bad.stderr
        nokey = subprocess.run(_cli("download", eid, str(tmp_path / "x"), "--server", base),
                               env=_env(), cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
        assert nokey.returncode == 2 and "MEGOVISTA_API_KEY" in nokey.stderr
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(30)
