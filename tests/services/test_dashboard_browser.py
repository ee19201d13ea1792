"""The QC dashboard end to end in headless Chromium, against a real ``megovista serve --embedded``.

Keys from ``megovista apikey create --embedded``; three uploads over HTTP on the test graph (one
that passes, one that fails QC with ``{"qc": {"gates": {"min_frames": 1000}}}``, one held
running) and one episode with the core's head, mano and qc artifacts (built from the
simulator's ground truth, :mod:`tests.services.dashboard_seed`) so that the plots have data.
In the browser: sign in, see the list, filter by state, open the failed episode (gates, an SVG
plot, the empty head/hand plots said so), override it with a reason and see it published, open
the seeded episode (trajectory, coverage, finger speed with its flags, the scale with its
uncertainty, thumbnails), the fleet page. ``MEGOVISTA_SCREENSHOTS=docs`` saves
``dashboard_list.png``, ``dashboard_episode.png`` and ``dashboard_fleet.png`` there.

Needs Debian's ``chromium`` and ``chromium-driver`` (``apt-get install -y chromium
chromium-driver``): skipped without them, failed under CI.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from benchmarks.devservers import free_port
from benchmarks.localfleet import REPO_ROOT
from services.db import Database
from services.settings import ServiceSettings
from services.storage import open_store
from tests.services.dashboard_seed import build_artifacts, seed_episode
from tests.services.graph_for_tests import GRAPH_PATH
from tests.services.helpers import upload, wait_state
from tests.services.webdriver import Browser, find_browser

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def browser_bins() -> tuple[str, str]:
    found = find_browser()
    if found is None:
        msg = ("headless Chromium is not installed (Debian: apt-get install -y chromium chromium-driver; "
               "or set MEGOVISTA_CHROMIUM and MEGOVISTA_CHROMEDRIVER)")
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return found


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MEGOVISTA_")}
    env.update({"PYTHONPATH": str(REPO_ROOT), "MEGOVISTA_GRAPH": GRAPH_PATH, "MEGOVISTA_HEARTBEAT_S": "0.2",
                "MEGOVISTA_LEASE_TTL_S": "2", "MEGOVISTA_RECONCILE_INTERVAL_S": "0.5",
                "MEGOVISTA_BROKER_URL": "redis://127.0.0.1:1/0",
                "MEGOVISTA_DATABASE_URL": "postgresql+psycopg://nobody@127.0.0.1:1/none"})
    return env


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "megovista_core.cli", *args]


def test_dashboard_in_headless_chromium(browser_bins: tuple[str, str], tmp_path: Path, tiny_episode: Path,
                                        recording: Path) -> None:
    t_start = time.monotonic()
    shots = os.environ.get("MEGOVISTA_SCREENSHOTS")
    shot_dir = (REPO_ROOT / shots) if shots and not Path(shots).is_absolute() else Path(shots) if shots else None
    data = tmp_path / "data"
    out = subprocess.run(_cli("apikey", "create", "--embedded", "--data", str(data), "--project", "lab",
                              "--scopes", "upload,read,review", "--name", "reviewer", "--json"),
                         env=_env(), cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    key = json.loads(out.stdout)["key"]
    # an episode the core's stages processed: written into the service's database and store
    settings = ServiceSettings.embedded(data)
    db = Database(settings.database_url)
    try:
        folders = build_artifacts(tiny_episode, tmp_path / "artifacts")
        qc_doc = json.loads((folders["qc"] / "qc.json").read_text())
        frozen = next(g for g in qc_doc["gates"] if g["name"] == "frozen_fingers")["detail"]["hands"]["left"]["ranges"][0]
        sim_id = seed_episode(db, open_store(settings.store_url), "lab", recording, folders, name="kitchen-sim",
                              masked=[{"hand": "left", "first_timestamp_ns": frozen["timestamps_ns"][0],
                                       "last_timestamp_ns": frozen["timestamps_ns"][1], "gate": "frozen_fingers",
                                       "value": 11}])
    finally:
        db.dispose()

    port = free_port()
    log = open(tmp_path / "serve.log", "wb")
    proc = subprocess.Popen(_cli("serve", "--embedded", "--data", str(data), "--port", str(port), "--workers", "2",
                                 "--log-level", "warning"),
                            env=_env(), cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=log, start_new_session=True)
    browser = None
    try:
        assert json.loads(proc.stdout.readline())["embedded"]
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
            good, r = upload(client, key, recording, parts=2, name="desk-good")
            assert r.status_code == 202, r.text
            bad, r = upload(client, key, recording, parts=2, name="desk-strict",
                            params={"qc": {"gates": {"min_frames": 1000}}})
            assert r.status_code == 202, r.text
            assert wait_state(client, key, good, ("published", "failed", "qc_failed"))["state"] == "published"
            assert wait_state(client, key, bad, ("published", "failed", "qc_failed"))["state"] == "qc_failed"
            held, r = upload(client, key, recording, parts=1, name="desk-running",
                             params={"brightness": {"hold_s": 40}})
            assert r.status_code == 202, r.text

        browser = Browser(*browser_bins, port=free_port())
        b = browser
        # sign in: the key is asked for once and kept for the tab
        b.get(base + "/dashboard")
        b.wait("#key-input")
        b.type("#key-input", key)
        b.click("#sign-in")
        b.wait("#episodes tbody tr[data-id]", check=lambda: len(b.find_all("#episodes tbody tr[data-id]")) == 4)
        assert "project lab" in b.texts("#who")[0]
        row = b.texts(f'#episodes tr[data-id="{bad}"]')[0]
        assert "qc_failed" in row and "coverage" in row, row
        # live progress of the held episode's running stage
        b.wait(f'#episodes tr[data-id="{held}"] .progress', timeout_s=20)
        b.wait(f'#episodes tr[data-id="{held}"]', text="brightness running", timeout_s=20)
        if shot_dir:
            b.screenshot(shot_dir / "dashboard_list.png")
        # the key survives a reload (sessionStorage), the list comes back without asking
        b.get(base + "/dashboard#/episodes")
        b.wait("#episodes tbody tr[data-id]")
        assert not b.find_all("#key-input")

        # filter by state, then search
        b.click('#f-state option[value="qc_failed"]')
        b.wait_until(lambda: b.attrs("#episodes tbody tr[data-id]", "data-state") == ["qc_failed", "qc_failed"],
                     "only qc_failed episodes are listed")
        assert "state=qc_failed" in b.script("return location.hash")
        b.type("#f-q", "strict")
        b.wait_until(lambda: b.attrs("#episodes tbody tr[data-id]", "data-id") == [bad],
                     "the search leaves the strict episode")
        # sort by fitted scale
        b.clear("#f-q")
        b.type("#f-q", "desk")
        b.click('#f-state option[value=""]')
        b.wait_until(lambda: len(b.find_all("#episodes tbody tr[data-id]")) == 3, "three desk episodes")
        b.click('button.sort[data-sort="name"]')
        b.wait_until(lambda: "sort=name" in b.script("return location.hash") and b.texts(
            "#episodes tbody tr[data-id] a.ep-link") == ["desk-strict", "desk-running", "desk-good"],
            "sorted by name, descending")

        # the failed episode: its gates with value and threshold, a plot, the empty plots said so
        b.click(f'#episodes tr[data-id="{bad}"] a.ep-link')
        b.wait('#gates tr[data-gate="coverage"]')
        gate = b.texts('#gates tr[data-gate="coverage"]')[0]
        assert "fail" in gate and "30" in gate and "1000" in gate, gate
        b.wait('svg.plot[data-plot="scale"] circle.point')
        assert b.find_all('svg.plot[data-plot="timeline"] rect.bar')
        assert "has no head stage" in b.texts('[data-empty="head"]')[0]
        assert "has no mano stage" in b.texts('[data-empty="coverage"]')[0]
        # the reviewer's override publishes it
        b.click('#override-verdict option[value="pass"]')
        b.type("#override-reason", "coverage gate too strict for this desk test")
        b.click("#override-submit")
        b.wait("#override-msg", text="published")
        b.wait("#episode-header .badge.st-published")
        b.wait("#override-note", text="coverage gate too strict")
        with httpx.Client(base_url=base, timeout=30) as client:
            e = client.get(f"/v1/episodes/{bad}", headers={"Authorization": f"Bearer {key}"}).json()
        assert e["state"] == "published" and e["qc"]["override"]["reason"].startswith("coverage gate")

        # the episode the core's stages processed: every plot has data
        b.get(base + f"/dashboard#/episode/{sim_id}")
        b.wait('svg.plot[data-plot="head-top"] polyline')
        for name in ("head-height", "coverage", "speed-left", "speed-right", "scale"):
            assert b.find_all(f'svg.plot[data-plot="{name}"] polyline, svg.plot[data-plot="{name}"] circle'), name
        assert b.find_all('svg.plot[data-plot="speed-left"] rect.band[data-kind="frozen"]')
        assert b.find_all('svg.plot[data-plot="speed-right"] path.mark')
        assert len(b.find_all('svg.plot[data-plot="scale"] circle.point')) == 1  # the IMU route is inconclusive
        assert "frozen_fingers" in b.texts("#masked-table")[0]
        frozen_row = b.texts('#gates tr[data-gate="frozen_fingers"]')[0]
        assert "L 9–19" in frozen_row, frozen_row
        b.wait_until(lambda: b.script("return [...document.querySelectorAll('#thumbs img[data-frame]')]"
                                      ".filter(i => i.complete && i.naturalWidth > 0).length") >= 3,
                     "the flagged frames' thumbnails load")
        b.click('#gates tr[data-gate="frozen_fingers"] .frame-chip')
        b.wait_until(lambda: b.script("const i = document.querySelector('#frame-view img');"
                                      "return !!i && i.complete && i.naturalWidth === 480"), "the large frame loads")
        assert "override" in b.texts("#review")[0].lower()
        if shot_dir:
            b.screenshot(shot_dir / "dashboard_episode.png")
        # an override of an episode processed under another plan is refused, and says why
        b.type("#override-reason", "looks fine to me")
        b.click("#override-submit")
        b.wait("#override-msg.error-text", text="plan")

        # the fleet page
        b.click('#nav a[data-route="fleet"]')
        b.wait('#queues tr[data-stage="brightness"]')
        b.wait("#workers tbody tr")
        b.wait('svg.plot[data-plot="durations"] rect.bar')
        b.wait('svg.plot[data-plot="throughput"] rect.bar')
        assert "1" in b.texts('#queues tr[data-stage="brightness"]')[0]  # the held run
        if shot_dir:
            b.screenshot(shot_dir / "dashboard_fleet.png")
        assert b.script("return document.querySelector('#js-errors').textContent") == ""
        # signing out forgets the key
        b.click("#sign-out")
        b.wait("#key-input")
        assert b.script("return sessionStorage.getItem('megovista.key')") is None
    finally:
        if browser is not None:
            browser.close()
        try:  # a held stage would keep the server's shutdown waiting
            httpx.post(f"http://127.0.0.1:{port}/v1/episodes/{held}/cancel", timeout=10,
                       headers={"Authorization": f"Bearer {key}"})
        except (httpx.HTTPError, NameError):
            pass
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(30)
        log.close()
    print(f"browser test took {time.monotonic() - t_start:.1f} s (after the simulated episode)")
