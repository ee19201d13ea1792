"""The QC dashboard's page and its routes (``services/api/routes/review.py``) on the embedded
service with the test graph: the episode list (verdict, gates, scale, duration, live progress;
filter, search, sort, pages), the plot data and the thumbnails of an episode with the core's
head/mano/qc artifacts (:mod:`tests.services.dashboard_seed`), the fleet numbers, scopes and
the project boundary. The browser test is ``test_dashboard_browser.py``."""

from __future__ import annotations

import json
import re
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from services.api import create_app
from services.api.dashboard import DASHBOARD_HTML
from services import review
from services.auth import create_api_key
from services.embedded import start_embedded
from tests.services.conftest import embedded_settings
from tests.services.dashboard_seed import FROZEN, SPIKE, WALL_S, build_artifacts, seed_episode
from tests.services.helpers import upload, wait_for, wait_state

DONE = ("published", "failed", "qc_failed", "canceled")


class World:
    """One embedded service with: a published and a QC-failed upload of the test graph, a
    duplicate upload, an episode seeded with the core's artifacts, and keys."""

    def __init__(self, root: Path, tiny_episode: Path, recording: Path) -> None:
        self.ctx, self.rt = start_embedded(embedded_settings(root / "data", rate_limit_per_s=0.0))
        self.client = TestClient(create_app(self.ctx))
        self.key, _ = create_api_key(self.ctx.db, "lab", "upload,read")
        self.reviewer, _ = create_api_key(self.ctx.db, "lab", "read,review")
        self.uploader, _ = create_api_key(self.ctx.db, "lab", "upload")
        self.other, _ = create_api_key(self.ctx.db, "elsewhere", "admin")
        self.good, r = upload(self.client, self.key, recording, parts=2, name="bench-good")
        assert r.status_code == 202, r.text
        self.bad, r = upload(self.client, self.key, recording, parts=1, name="bench-strict",
                             params={"qc": {"gates": {"min_frames": 1000}}})
        assert r.status_code == 202, r.text
        assert wait_state(self.client, self.key, self.good, DONE)["state"] == "published"
        assert wait_state(self.client, self.key, self.bad, DONE)["state"] == "qc_failed"
        self.dup, r = upload(self.client, self.key, recording, parts=3, name="bench-again")
        assert r.status_code == 200 and r.json()["duplicate_of"] == self.good
        self.folders = build_artifacts(tiny_episode, root / "artifacts")
        self.qc_doc = json.loads((self.folders["qc"] / "qc.json").read_text())
        self.masked = [{"hand": "left", "first_timestamp_ns": 1, "last_timestamp_ns": 2, "gate": "frozen_fingers",
                        "value": 11}]
        self.sim = seed_episode(self.ctx.db, self.ctx.store, "lab", recording, self.folders, name="kitchen-sim",
                                masked=self.masked)

    def h(self, key: str | None = None) -> dict:
        return {"Authorization": f"Bearer {key or self.key}"}

    def get(self, path: str, key: str | None = None, **params) -> dict:
        r = self.client.get(path, headers=self.h(key), params=params)
        assert r.status_code == 200, (path, r.status_code, r.text)
        return r.json()

    def close(self) -> None:
        self.rt.stop()
        self.ctx.close()


@pytest.fixture(scope="module")
def world(tiny_episode: Path, recording: Path) -> Iterator[World]:
    root = Path(tempfile.mkdtemp(prefix="megovista-dashboard-test-"))
    w = World(root, tiny_episode, recording)
    yield w
    w.close()
    shutil.rmtree(root, ignore_errors=True)


# ------------------------------------------------------------------------------ the page

def test_dashboard_is_one_self_contained_page(world: World) -> None:
    r = world.client.get("/dashboard")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    html = r.text
    assert html == DASHBOARD_HTML and "MEgoVista" in html
    # nothing from elsewhere: no script or style sheet by URL, no URL but the SVG namespace
    assert not re.search(r"<script[^>]+src=|<link[^>]+href=|@import", html)
    assert set(re.findall(r"https?://[^\s\"'`)]+", html)) == {"http://www.w3.org/2000/svg"}
    for route in ("#/episodes", "#/episode/", "#/fleet"):
        assert route in html
    assert "sessionStorage" in html and '"Authorization": "Bearer "' in html
    assert "localStorage" not in html  # the key lives for the tab's session only
    assert "innerHTML" not in html  # names and messages go in as text, never as markup
    for path in ("/v1/review/episodes", "/review/plots", "/review/frames/", "/v1/review/fleet", "/qc/override",
                 "/v1/qc/summary", "/v1/review/me"):
        assert path in html, path


def test_review_routes_need_the_read_scope_and_stay_in_the_project(world: World) -> None:
    paths = ["/v1/review/me", "/v1/review/episodes", "/v1/review/fleet", f"/v1/episodes/{world.sim}/review/plots",
             f"/v1/episodes/{world.sim}/review/frames/3.jpg"]
    for path in paths:
        assert world.client.get(path).status_code == 401, path
        assert world.client.get(path, headers=world.h("mgv_000000000000_forged")).status_code == 401, path
        assert world.client.get(path, headers=world.h(world.uploader)).status_code == 403, path
        assert world.client.get(path, headers=world.h(world.reviewer)).status_code == 200, path
    for path in paths[3:]:  # another project's episode does not exist, for every scope
        r = world.client.get(path, headers=world.h(world.other))
        assert r.status_code == 404 and world.sim not in r.text.replace(f"no episode {world.sim}", ""), path
    assert world.get("/v1/review/episodes", world.other)["total"] == 0
    theirs = world.get("/v1/review/fleet", world.other)
    assert theirs["workers"] == [] and all(d["count"] == 0 for d in theirs["stage_durations_s"])
    assert world.get("/v1/review/me", world.reviewer) == {"project": "lab", "scopes": ["read", "review"]}
    spec = world.client.get("/openapi.json").json()["paths"]
    for path in ("/v1/review/me", "/v1/review/episodes", "/v1/review/fleet",
                 "/v1/episodes/{episode_id}/review/plots", "/v1/episodes/{episode_id}/review/frames/{frame}.jpg"):
        assert path in spec, path


# ------------------------------------------------------------------------------ the list

def test_episode_list_shows_verdict_gates_scale_and_duration(world: World) -> None:
    lst = world.get("/v1/review/episodes")
    items = {i["id"]: i for i in lst["items"]}
    assert lst["total"] == 4 and set(items) == {world.good, world.bad, world.dup, world.sim}
    assert lst["counts"] == {"published": 2, "qc_failed": 2}
    good, bad, dup, sim = (items[i] for i in (world.good, world.bad, world.dup, world.sim))
    assert good["state"] == "published" and good["verdict"] == "pass" and good["failing_gates"] == []
    assert bad["state"] == "qc_failed" and bad["verdict"] == "fail" and bad["failing_gates"] == ["coverage"]
    assert bad["fitted_scale"] == pytest.approx(good["fitted_scale"]) and 0.9 < good["fitted_scale"] < 1.1
    assert dup["duplicate_of"] == world.good and dup["state"] == "published" and dup["verdict"] == "pass"
    assert sim["failing_gates"] == ["frozen_fingers", "solver_spikes", "coverage_head"]
    assert sim["fitted_scale"] == pytest.approx(1.0041)
    for i in (good, bad, sim):
        assert i["finished"] and i["duration_s"] is not None and i["duration_s"] >= 0
        assert i["progress"] == 100.0 and i["running"] == []
    assert sim["duration_s"] == pytest.approx(sum(WALL_S.values()) + 5, abs=1)


def test_episode_list_filters_searches_sorts_and_pages(world: World) -> None:
    ids = lambda **p: [i["id"] for i in world.get("/v1/review/episodes", **p)["items"]]  # noqa: E731
    assert set(ids(state="qc_failed")) == {world.bad, world.sim}
    assert ids(state="running") == [] and ids(state="active") == []
    assert set(ids(verdict="pass")) == {world.good, world.dup}
    assert set(ids(verdict="fail", gate="frozen_fingers")) == {world.sim}
    assert ids(gate="coverage") == [world.bad]
    assert ids(q="STRICT") == [world.bad] and ids(q=world.sim[:8]) == [world.sim] and ids(q="nothing") == []
    assert ids(sort="name", order="asc") == [world.dup, world.good, world.bad, world.sim]
    assert ids(sort="name", order="desc") == [world.sim, world.bad, world.good, world.dup]
    by_dur = ids(sort="duration", order="desc")
    assert by_dur[0] == world.sim
    assert ids(sort="created_at", order="desc") == [world.dup, world.bad, world.good, world.sim]  # seeded "a minute ago"
    assert ids(sort="created_at", order="asc") == [world.sim, world.good, world.bad, world.dup]
    assert ids(sort="fitted_scale", order="asc")[0] == world.sim
    page1, page2 = ids(limit=3), ids(limit=3, offset=3)
    assert len(page1) == 3 and len(page2) == 1 and set(page1 + page2) == {world.good, world.bad, world.dup, world.sim}
    r = world.get("/v1/review/episodes", limit=1)
    assert r["total"] == 4 and len(r["items"]) == 1
    for bad in ({"state": "bogus"}, {"verdict": "maybe"}, {"sort": "size"}, {"limit": 0}, {"limit": 201},
                {"order": "up"}, {"offset": -1}):
        assert world.client.get("/v1/review/episodes", params=bad, headers=world.h()).status_code == 422, bad


def test_live_progress_of_a_running_stage(world: World, recording: Path) -> None:
    eid, r = upload(world.client, world.key, recording, parts=1, name="bench-hold",
                    params={"brightness": {"hold_s": 20}})
    assert r.status_code == 202, r.text
    try:
        def item() -> dict:
            return next(i for i in world.get("/v1/review/episodes", state="active")["items"] if i["id"] == eid)

        def held(i: dict) -> dict:
            return next((x for x in i["running"] if x["stage"] == "brightness"), {})

        first = wait_for(item, lambda i: held(i).get("message") == "holding", timeout_s=20)
        assert first["state"] == "running" and not first["finished"] and first["verdict"] is None
        assert held(first)["status"] == "running" and 0 < first["progress"] < 100
        wait_for(item, lambda i: held(i).get("progress", 0) > held(first)["progress"], timeout_s=10)
        assert world.get("/v1/review/episodes", sort="progress", order="asc", state="active")["items"][0]["id"] == eid
        fleet = world.get("/v1/review/fleet")
        q = {x["stage"]: x for x in fleet["queues"]}
        assert q["brightness"]["running"] == 1 and fleet["episodes_active"] == 1
        assert any(w["running"] and w["running"][0]["episode_id"] == eid for w in fleet["workers"])
    finally:
        world.client.post(f"/v1/episodes/{eid}/cancel", headers=world.h())
        wait_state(world.client, world.key, eid, DONE)
        world.client.post(f"/v1/episodes/{eid}/cancel", headers=world.h())


def test_override_shows_in_the_list(world: World, recording: Path) -> None:
    eid, r = upload(world.client, world.key, recording, parts=1, name="bench-override",
                    params={"qc": {"gates": {"min_frames": 999}}})
    assert wait_state(world.client, world.key, eid, DONE)["state"] == "qc_failed"
    r = world.client.post(f"/v1/episodes/{eid}/qc/override", headers=world.h(world.reviewer),
                          json={"verdict": "pass", "reason": "checked by hand"})
    assert r.status_code == 200 and r.json()["state"] == "published", r.text
    item = world.get("/v1/review/episodes", verdict="overridden")["items"]
    assert [i["id"] for i in item] == [eid]
    assert item[0]["verdict"] == "pass" and item[0]["stage_verdict"] == "fail" and item[0]["state"] == "published"
    # an episode processed under another plan is shown, never driven: its override is refused
    r = world.client.post(f"/v1/episodes/{world.sim}/qc/override", headers=world.h(world.reviewer),
                          json={"verdict": "pass", "reason": "looks fine"})
    assert r.status_code == 409 and r.json()["detail"]["field"] == "plan"


# ------------------------------------------------------------------------------ plots

def test_plots_of_a_test_graph_episode_say_what_is_missing(world: World) -> None:
    p = world.get(f"/v1/episodes/{world.bad}/review/plots")
    assert p["head"] is None and p["coverage"] is None and p["speed"] is None and p["frames"] is None
    assert any("no head trajectory: the plan (ingest, brightness, imu, motion, qc) has no head stage" in n
               for n in p["notes"])
    assert any("has no mano stage" in n for n in p["notes"])
    assert p["scale"]["value"] == pytest.approx(world.get(f"/v1/episodes/{world.bad}/qc")["fitted_scale"])
    assert p["scale"]["routes"] == [] and p["scale"]["passed"] is True
    assert p["flagged_frames"] == [] and p["masked"] == [] and p["thumbnails"] and not p["skeletons"]
    # a duplicate shows its original's
    d = world.get(f"/v1/episodes/{world.dup}/review/plots")
    assert d["episode_id"] == world.dup and d["scale"] == world.get(f"/v1/episodes/{world.good}/review/plots")["scale"]


def test_plots_of_an_episode_with_head_and_hand_artifacts(world: World) -> None:
    r = world.client.get(f"/v1/episodes/{world.sim}/review/plots", headers=world.h())
    assert r.status_code == 200 and len(r.content) < 20_000
    p = r.json()
    assert p["frames"] == 30 and p["notes"] == [] and p["duration_s"] == pytest.approx(29 / 30, abs=1e-3)
    head = p["head"]
    assert len(head["t_s"]) == len(head["x"]) == len(head["z"]) == 30 and head["t_s"][0] == 0.0
    truth = np.loadtxt(world.folders["head"] / "head_trajectory.tum")
    assert head["x"] == pytest.approx(truth[:, 1], abs=1e-4) and head["z"] == pytest.approx(truth[:, 3], abs=1e-4)
    assert head["path_length_m"] > 0 and head["missing"] == [{"frames": [27, 29], "t_s": [0.9, 0.967]}]
    cov = p["coverage"]["hands"]
    assert set(cov) == {"left", "right"} and cov["left"]["what"] == "observed"
    assert cov["left"]["overall"] == pytest.approx(22 / 30, abs=1e-4) and cov["left"]["threshold"] == 0.5
    assert min(cov["left"]["fraction"]) == 0.0 and max(cov["left"]["fraction"]) == 1.0
    assert cov["right"]["missing"][0]["frames"] == [0, 3]
    left, right = p["speed"]["hands"]["left"], p["speed"]["hands"]["right"]
    assert p["speed"]["unit"] == "mm/frame" and p["speed"]["frozen_threshold"] == 0.02
    assert left["speed"][0] is None and len(left["speed"]) == 30
    a, b = FROZEN
    assert max(left["speed"][a + 2:b + 1]) < 1e-3 < max(x for x in left["speed"] if x is not None)
    assert left["frozen"][0]["frames"][1] == b and left["frozen"][0]["t_s"][0] > 0
    assert {"frames": [SPIKE, SPIKE], "t_s": [round(SPIKE / 30, 3)] * 2} in [
        {"frames": s["frames"], "t_s": [round(t, 3) for t in s["t_s"]]} for s in right["spikes"]]
    scale = p["scale"]
    assert scale["value"] == pytest.approx(1.0041) and scale["max_abs_error"] == 0.02 and scale["passed"]
    routes = {x["name"]: x for x in scale["routes"]}
    assert routes["stereo_seed"] == {"name": "stereo_seed", "scale": 1.0041, "sigma": 0.0021, "conclusive": True,
                                     "reason": ""}
    assert routes["imu"]["conclusive"] is False and routes["imu"]["reason"]
    assert scale["decisive_route"] == "stereo_seed"
    t0 = p["t0_ns"]
    assert p["masked"] == [{**world.masked[0], "t_s": [round((1 - t0) * 1e-9, 3), round((2 - t0) * 1e-9, 3)]}]
    flagged = {f["frame"]: f for f in p["flagged_frames"]}
    assert {14, 28} <= set(flagged) and "frozen_fingers" in flagged[14]["gates"]
    assert flagged[28]["gates"] == ["coverage_head"] and flagged[28]["range"] == [27, 29]
    assert p["thumbnails"] and p["skeletons"]
    # stage artifacts are immutable: the second answer comes from the cache, the same
    cached = list((Path(world.ctx.settings.work_dir) / "review-cache").glob("plots-*.json"))
    assert cached and world.get(f"/v1/episodes/{world.sim}/review/plots") == p


def test_long_series_are_decimated(world: World, recording: Path, tmp_path: Path) -> None:
    n = 9000
    head = tmp_path / "head"
    head.mkdir()
    t = np.arange(n) / 30.0
    rows = [f"{1000 + k / 30.0:.9f} {np.cos(k / 500):.6f} {np.sin(k / 500):.6f} {1.6 + 0.01 * np.sin(k / 50):.6f} 0 0 0 1"
            for k in range(n)]
    (head / "head_trajectory.tum").write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(rows) + "\n")
    qc = tmp_path / "qc"
    qc.mkdir()
    (qc / "qc.json").write_text(json.dumps({"verdict": "pass", "gates": [
        {"name": "coverage_head", "value": 1.0, "threshold": 0.95, "passed": True,
         "detail": {"missing": []}}]}))
    eid = seed_episode(world.ctx.db, world.ctx.store, "lab", recording, {"head": head, "qc": qc}, name="long")
    p = world.get(f"/v1/episodes/{eid}/review/plots")
    assert p["frames"] == n and len(p["head"]["t_s"]) == review.MAX_POINTS == len(p["head"]["z"])
    assert p["head"]["t_s"][0] == 0.0 and p["head"]["t_s"][-1] == pytest.approx(t[-1], abs=1e-3)
    assert p["speed"] is None and any("mano" in x for x in p["notes"])
    # the largest value of each bucket is kept: a one-frame spike survives decimation
    v = np.zeros(n)
    v[4321] = 9.0
    tb, vb = review._bucket_max(t, v)
    assert len(vb) <= review.MAX_POINTS and vb.max() == 9.0
    assert len(review._stride(n)) == review.MAX_POINTS and review._stride(10).tolist() == list(range(10))


# ------------------------------------------------------------------------------ thumbnails

def _jpeg(world: World, eid: str, frame: int, **params) -> tuple[np.ndarray, dict]:
    r = world.client.get(f"/v1/episodes/{eid}/review/frames/{frame}.jpg", headers=world.h(), params=params)
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg", r.text
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    return img, dict(r.headers)


def test_thumbnails_draw_the_label_skeletons_on_the_mid_image(world: World) -> None:
    drawn, hd = _jpeg(world, world.sim, SPIKE)
    assert drawn.shape == (320, 320, 3) and hd["x-hands-drawn"] == "left,right"
    assert len(hd["x-frame-timestamp-ns"]) > 10 and "max-age" in hd["cache-control"]
    plain, hp = _jpeg(world, world.bad, SPIKE)  # the same recording, no hand labels
    assert hp["x-hands-drawn"] == "none"
    diff = np.abs(drawn.astype(int) - plain.astype(int)).sum(axis=2) > 80
    assert 100 < diff.sum() < 0.2 * diff.size  # the skeletons, not the whole image
    # where the overlay is: around the projected label joints
    from megovista_core.recording.reader import Recording

    with Recording(world.ctx.store.root / f"episodes/{world.sim}/recording.mcap") as rec:
        model = rec.calibration.mid.model
    rows = [ln.split(",") for ln in (world.folders["mano"] / "hands_mid.csv").read_text().splitlines()[1:]]
    ts = int(hd["x-frame-timestamp-ns"])
    joints = np.array([[float(v) for v in r[4:]] for r in rows if int(r[0]) == ts]).reshape(-1, 21, 3)
    uv, _ = model.project(joints.reshape(-1, 3))
    uv = np.round(uv * 320 / model.width).astype(int)
    ys, xs = np.nonzero(diff)
    margin = 20  # line width, joint dots, the L/R letter and JPEG's 8x8 blocks
    assert xs.min() >= uv[:, 0].min() - margin and xs.max() <= uv[:, 0].max() + margin
    assert ys.min() >= uv[:, 1].min() - margin and ys.max() <= uv[:, 1].max() + margin
    small, _ = _jpeg(world, world.sim, 0, width=96)
    assert small.shape[1] == 96


def test_thumbnail_errors(world: World) -> None:
    base = f"/v1/episodes/{world.sim}/review/frames"
    r = world.client.get(f"{base}/30.jpg", headers=world.h())
    assert r.status_code == 404 and "30 frames" in r.text
    for bad in ("-1.jpg", "x.jpg", "3.jpg?width=10", "3.jpg?width=5000"):
        assert world.client.get(f"{base}/{bad}", headers=world.h()).status_code == 422, bad
    assert world.client.get(f"{base}/3.png", headers=world.h()).status_code == 404
    # an upload that never committed has no recording to show
    r = world.client.post("/v1/episodes", json={"name": "open"}, headers=world.h())
    eid = r.json()["id"]
    r = world.client.get(f"/v1/episodes/{eid}/review/frames/0.jpg", headers=world.h())
    assert r.status_code == 404 and "no committed recording" in r.text
    p = world.get(f"/v1/episodes/{eid}/review/plots")
    assert p["thumbnails"] is False and p["head"] is None and p["scale"] is None


# ------------------------------------------------------------------------------ fleet

def test_fleet_numbers(world: World) -> None:
    f = world.get("/v1/review/fleet", window_min=60, hours=1)
    assert [q["stage"] for q in f["queues"]] == ["ingest", "brightness", "imu", "motion", "qc"]
    owners = {w["owner"] for w in f["workers"]}
    assert "sim-worker:1" in owners and any(o.startswith("embedded:") for o in owners)
    dur = {d["stage"]: d for d in f["stage_durations_s"]}
    assert dur["ingest"]["count"] >= 2 and dur["ingest"]["p50"] <= dur["ingest"]["p99"] <= dur["ingest"]["max"]
    assert dur["head"]["count"] >= 1 and dur["head"]["p95"] == 21.5  # the seeded episodes' head runs
    wait = {d["stage"]: d for d in f["queue_wait_s"]}
    assert wait["qc"]["count"] >= 2 and wait["qc"]["p50"] >= 0
    assert f["broker_queue_depths"] is None and "metrics" in f["broker_note"]
    for bad in ({"window_min": 0}, {"hours": 0}, {"hours": 10 ** 6}):
        assert world.client.get("/v1/review/fleet", params=bad, headers=world.h()).status_code == 422


def test_published_label_files_are_read_when_the_stage_folder_has_none(world: World, recording: Path,
                                                                       tmp_path: Path) -> None:
    qc = tmp_path / "qc"
    qc.mkdir()
    (qc / "qc.json").write_text(json.dumps({"verdict": "pass", "gates": []}))
    eid = seed_episode(world.ctx.db, world.ctx.store, "lab", recording, {"qc": qc}, name="labels-only")
    assert world.get(f"/v1/episodes/{eid}")["state"] == "published"
    from services.storage import keys

    for name in ("head_trajectory.tum", "hands_mid.csv"):  # published, but not in the stage folders
        src = {"head_trajectory.tum": world.folders["head"], "hands_mid.csv": world.folders["mano"]}[name] / name
        world.ctx.store.put_bytes(keys.labels_prefix(eid) + name, src.read_bytes())
    p = world.get(f"/v1/episodes/{eid}/review/plots")
    assert len(p["head"]["x"]) == 30 and p["skeletons"] and p["speed"] is None
    _, h = _jpeg(world, eid, SPIKE)
    assert h["x-hands-drawn"] == "left,right"
    objects = Path(world.ctx.settings.work_dir) / "review-cache" / "objects"
    assert not list(objects.glob("tmp-*"))  # label copies are not kept: the folder can be republished
